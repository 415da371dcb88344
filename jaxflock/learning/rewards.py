"""Rewards and episode ends of the learning environment: pure functions, chosen
per run as values (SPEC 5's are the defaults).

- A **reward** is ``reward(before, after, kinds, params) -> [N]``: each drone's
  reward for the step from ``before`` to ``after`` (SPEC 3 states), given the
  step's removal kinds [N] int8. Rows that are not valid (the leader, drones
  removed before the step) are masked out afterwards, and the run's
  ``reward_scaling`` multiplies the rest, so a reward need not do either.
- A **truncation** is ``truncation(params, state) -> bool``: the episode ends
  here without being terminated (the time limit is the run's
  ``episode_length`` and an approach's own rule, such as movement vector II's
  distance rule, is the approach's ``truncation``; both are added to it).

Names are the command line's and the recipes' handles, through
:func:`register_reward` and :func:`register_truncation`; a run records the
name of the value it used (a function's ``__name__``, or its ``name``).
"""

from __future__ import annotations

import numbers
from typing import Callable

import jax
import jax.numpy as jnp

from ..sim import dynamics

Reward = Callable[[dynamics.SwarmState, dynamics.SwarmState, jax.Array, dynamics.EnvParams], jax.Array]
Truncation = Callable[[dynamics.EnvParams, dynamics.SwarmState], jax.Array]


def spec5_reward(before, after, kinds, params):
    """SPEC 5: -1000 for a drone contact, -500 for an obstacle or the floor,
    else ``20 - |p_L - p_i|`` at the new positions."""
    dist = jnp.sqrt(jnp.sum((after.pos - after.pos[0]) ** 2, axis=-1))
    return jnp.where(
        kinds == dynamics.DRONE,
        -1000.0,
        jnp.where((kinds == dynamics.OBSTACLE) | (kinds == dynamics.FLOOR), -500.0, 20.0 - dist),
    )


def spec5_truncation(params, state):
    """SPEC 5: fewer than half the drones are alive."""
    return jnp.sum(state.alive) < state.pos.shape[0] / 2


def comfort_reward(k: float = 0.5, radius: float = 6.0) -> Reward:
    """A shaping option: SPEC 5's reward less ``k`` per unit of
    leader distance beyond ``radius`` for a member that was not removed.

    Registered as ``comfort`` with its defaults. A shaped model is still
    scored with SPEC 5's metrics; the probe that measured it
    (``experiments/shaping_probe.py``) found it does not pull members closer.
    """
    for name, v in (("k", k), ("radius", radius)):
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not 0 <= v <= 1e6:
            raise ValueError(f"comfort reward: {name} must be a number in [0, 1e6], got {v!r}")
    k, radius = float(k), float(radius)

    def reward(before, after, kinds, params):
        dist = jnp.sqrt(jnp.sum((after.pos - after.pos[0]) ** 2, axis=-1))
        penalty = k * jnp.maximum(dist - radius, 0.0)
        return spec5_reward(before, after, kinds, params) - jnp.where(kinds == dynamics.NONE, penalty, 0.0)

    reward.__name__ = f"comfort_k{k:g}_r{radius:g}"
    return reward


REWARDS: dict[str, Reward] = {"spec5": spec5_reward, "comfort": comfort_reward()}
TRUNCATIONS: dict[str, Truncation] = {"spec5": spec5_truncation}


def name_of(fn: Callable, what: str = "reward") -> str:
    """The recorded name of a reward or truncation value."""
    table = REWARDS if what == "reward" else TRUNCATIONS
    for name, registered in table.items():
        if registered is fn:
            return name
    name = getattr(fn, "name", None) or getattr(fn, "__name__", None)
    if not isinstance(name, str) or not name or name == "<lambda>":
        raise ValueError(
            f"a {what} needs a name to be recorded: give the function a name (def, not lambda) "
            f"or a 'name' attribute, got {fn!r}"
        )
    if name in table:  # the record would read back as the registered one
        raise ValueError(
            f"{what} name {name!r} is a registered {what}'s and this function is another: "
            f"give yours its own name (or register it with register_{what}(..., replace=True))"
        )
    return name


def _register(table: dict, what: str, name: str, fn: Callable, replace: bool) -> Callable:
    if not isinstance(name, str) or not name:
        raise ValueError(f"a {what} needs a non-empty name, got {name!r}")
    if not callable(fn):
        raise ValueError(f"{what} {name!r} must be a function, got {type(fn).__name__}")
    if name in table and table[name] is not fn and (name == "spec5" or not replace):
        raise ValueError(
            f"{what} name {name!r} is taken; choose another name" + ("" if name == "spec5" else " or pass replace=True")
        )
    table[name] = fn
    return fn


def register_reward(name: str, fn: Reward, replace: bool = False) -> Reward:
    """Give a reward function a handle for recipes and the command line."""
    return _register(REWARDS, "reward", name, fn, replace)


def register_truncation(name: str, fn: Truncation, replace: bool = False) -> Truncation:
    """Give a truncation function a handle for recipes and the command line."""
    return _register(TRUNCATIONS, "truncation", name, fn, replace)


def resolve(value, what: str = "reward") -> Callable:
    """A reward (or truncation) value from a value or a registered name."""
    table = REWARDS if what == "reward" else TRUNCATIONS
    if callable(value):
        return value
    if isinstance(value, str) and value in table:
        return table[value]
    raise ValueError(
        f"unknown {what} {value!r}: use one of {', '.join(table)} (or register your own with "
        f"jaxflock.learning.rewards.register_{what})"
    )
