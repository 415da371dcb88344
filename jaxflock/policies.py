"""Policies: what picks each member's action at a step.

A policy is a pytree with a static ``approach`` name and a method
``directions(params, state, key) -> [N, 3]`` giving every member's new unit
direction. Both simulators take the same policy objects: the JAX
environment passes its own state, the PyBullet harness a state built from
PyBullet's bodies.
"""

from __future__ import annotations

import math
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import approaches
from .dynamics import EnvParams, SwarmState
from .principles import NAMES as PRINCIPLE_NAMES

#: Table 1 of the paper / SPEC 4: [alignment, cohesion, separation, leader, avoidance].
BOIDS_OPTIONS = {
    1: (0.5, 0.4, 0.3, 0.6, 0.7),
    2: (0.3, 0.2, 0.4, 0.9, 0.6),
    3: (0.2, 0.3, 0.7, 0.4, 0.9),
    4: (0.4, 0.8, 0.2, 0.5, 0.6),
}


class Policy(Protocol):
    approach: str

    def directions(self, params: EnvParams, state: SwarmState, key: jax.Array) -> jax.Array: ...


def check_weights(weights) -> np.ndarray:
    """Five finite, non-negative weights, or a ValueError naming the bad one."""
    try:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"boids weights must be 5 numbers, got {weights!r}") from None
    if w.shape != (5,):
        raise ValueError(f"boids weights must be 5 numbers ({', '.join(PRINCIPLE_NAMES)}), got {w.size}")
    for name, v in zip(PRINCIPLE_NAMES, w):
        if not math.isfinite(v) or v < 0:
            raise ValueError(f"boids weight {name} must be a finite number >= 0, got {v!r}")
    return w


@struct.dataclass
class BoidsPolicy:
    """Fixed weights for every member (the paper's baseline, SPEC 3.4).

    Attributes:
      weights: [5] alignment, cohesion, separation, leader-following, avoidance.
    """

    weights: jax.Array
    label: str = struct.field(pytree_node=False, default="custom")
    approach: str = struct.field(pytree_node=False, default="boids")

    @classmethod
    def option(cls, k: int) -> "BoidsPolicy":
        """Option 1-4 of the paper's Table 1."""
        if isinstance(k, bool) or k not in BOIDS_OPTIONS:
            raise ValueError(f"unknown boids option {k!r}: use 1, 2, 3 or 4")
        return cls(jnp.asarray(BOIDS_OPTIONS[k]), label=f"option {k}")

    @classmethod
    def custom(cls, weights) -> "BoidsPolicy":
        return cls(jnp.asarray(check_weights(weights)), label="custom")

    def directions(self, params: EnvParams, state: SwarmState, key: jax.Array) -> jax.Array:
        return approaches.weighted_directions(state, self.weights)
