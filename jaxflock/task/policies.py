"""Policies: what picks each member's action at a step.

A policy is a pytree with a static ``approach`` (an
:class:`~jaxflock.task.approaches.Approach` value, or a registered name) and a
method ``act(obs, key) -> action``: observations in the approach's layout ([N, obs], or [1, obs] for a
centralised approach), actions in its box. Each simulator builds the
observations from its own state and turns actions into directions itself
(SPEC 3.4), so both take the same policy objects: the JAX environment through
:func:`jaxflock.task.approaches.get`, the PyBullet harness from PyBullet's bodies.
"""

from __future__ import annotations

import math
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..native import kernels
from ..sim.dynamics import EnvParams, SwarmState
from ..sim.principles import NAMES as PRINCIPLE_NAMES
from . import approaches, formation, function_checks

#: Table 1 of the paper / SPEC 4: [alignment, cohesion, separation, leader, avoidance].
BOIDS_OPTIONS = {
    1: (0.5, 0.4, 0.3, 0.6, 0.7),
    2: (0.3, 0.2, 0.4, 0.9, 0.6),
    3: (0.2, 0.3, 0.7, 0.4, 0.9),
    4: (0.4, 0.8, 0.2, 0.5, 0.6),
}


class Policy(Protocol):
    approach: approaches.Approach | str

    def act(self, obs: jax.Array, key: jax.Array) -> jax.Array: ...


def member_directions(policy, params: EnvParams, state: SwarmState, key: jax.Array) -> jax.Array:
    """New unit directions [N, 3] of one swarm's members under ``policy`` (JAX).

    With the step kernel (``params.step_kernel``) a policy that has a kernel
    form (``with_kernel()``: a trained network's) runs in it too."""
    return steering(policy, params, state, key)(state)


def steering(policy, params: EnvParams, state: SwarmState, key: jax.Array):
    """``state -> [N, 3]`` directions under ``policy``: its actions are chosen
    once, from ``state`` (the step's snapshot), and steered on whatever state
    the update hands it (the same snapshot, or the swarm as a drone of a
    sequential update sees it)."""
    function_checks.check_policy_value(policy)
    approach = approaches.get(policy.approach)
    function_checks.check_approach(approach, params, state)  # once per trace, on shapes only
    policy = kernels.policy_in_step(params, policy)
    obs = approach.observe(params, state)
    function_checks.check_policy_actions(policy, approach, obs, key)
    action = policy.act(obs, key)
    return approaches.Steering(approach, params, action)


#: The largest boids weight: five unit vectors times it stay far inside float32.
MAX_WEIGHT = 1e6


def check_weights(weights) -> np.ndarray:
    """Five finite, non-negative weights, or a ValueError naming the bad one."""
    try:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"boids weights must be 5 numbers, got {weights!r}") from None
    if w.shape != (5,):
        raise ValueError(f"boids weights must be 5 numbers ({', '.join(PRINCIPLE_NAMES)}), got {w.size}")
    for name, v in zip(PRINCIPLE_NAMES, w):
        # weights are relative; past MAX_WEIGHT their weighted sum could overflow float32
        if not math.isfinite(v) or v < 0 or v > MAX_WEIGHT:
            raise ValueError(f"boids weight {name} must be a finite number in [0, {MAX_WEIGHT:g}], got {float(v)!r}")
    return w


@struct.dataclass
class BoidsPolicy:
    """Fixed weights for every member (the paper's baseline, SPEC 3.4).

    Attributes:
      weights: [5] alignment, cohesion, separation, leader-following, avoidance.
    """

    weights: jax.Array
    approach: approaches.Approach = struct.field(pytree_node=False, default=approaches.BOIDS)

    @classmethod
    def option(cls, k: int) -> "BoidsPolicy":
        """Option 1-4 of the paper's Table 1."""
        if isinstance(k, bool) or k not in BOIDS_OPTIONS:
            raise ValueError(f"unknown boids option {k!r}: use 1, 2, 3 or 4")
        # no label in the pytree: the four options are one compiled program
        return cls(jnp.asarray(BOIDS_OPTIONS[k]))

    @classmethod
    def custom(cls, weights) -> "BoidsPolicy":
        return cls(jnp.asarray(check_weights(weights)))

    def act(self, obs: jax.Array, key: jax.Array) -> jax.Array:
        """The same five weights for every row of ``obs`` ([N, 0] for boids)."""
        return jnp.broadcast_to(self.weights, obs.shape[:1] + (5,))


@struct.dataclass
class FormationPolicy:
    """The formation rule with fixed gains for every member (a baseline).

    Attributes:
      gains: [6] in ``GAIN_NAMES`` order.
    """

    gains: jax.Array
    approach: approaches.Approach = struct.field(pytree_node=False, default=approaches.FORMATION)

    @classmethod
    def of(cls, gains: "formation.Formation | None" = None) -> "FormationPolicy":
        """The policy of checked gains (build it this way, not from a raw array)."""
        return cls(formation.check_formation(gains).as_array())

    def act(self, obs: jax.Array, key: jax.Array) -> jax.Array:
        return jnp.broadcast_to(self.gains, obs.shape[:1] + (len(formation.GAIN_NAMES),))
