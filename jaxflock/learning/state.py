"""The trainer's pytrees: the evolving :class:`TrainState` and the rollout
:class:`Batch`, with the reshapes the losses and minibatches take."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics
from flax import struct

from . import training_env
from .networks import NetworkParams


@struct.dataclass
class TrainState:
    """Everything that evolves during training (checkpointed whole).

    ``overflow`` is sticky: some neighbour list overflowed since the start.
    Drone-steps so far are ``iteration * cfg.drone_steps_per_iteration``
    (computed on the host, so no counter can wrap).
    """

    params: NetworkParams
    normalizer: running_statistics.RunningStatisticsState
    opt_state: Any
    env_state: training_env.RLState
    key: jax.Array
    iteration: jax.Array
    overflow: jax.Array


@struct.dataclass
class Batch:
    """Rollout data, [U * E, T, N, ...] (trajectories, time, drones)."""

    obs: jax.Array
    raw_action: jax.Array
    log_prob: jax.Array
    reward: jax.Array
    valid: jax.Array
    termination: jax.Array
    truncation: jax.Array
    next_obs: jax.Array  # [U * E, N, obs]: the observation after the last step
    # advantages and value targets [U * E, T, N] computed once from the rollout
    # (``advantages="rollout"``); None: each minibatch's loss computes its own
    advantage: jax.Array | None = None
    target: jax.Array | None = None


def time_major(x: jax.Array) -> jax.Array:
    """[B, T, N] -> [T, B * N]: the losses' layout (time first, every drone-trajectory a column)."""
    return jnp.swapaxes(x, 0, 1).reshape(x.shape[1], x.shape[0] * x.shape[2])


def drone_columns(batch: Batch) -> Batch:
    """[B, T, N, ...] -> [B * N, T, 1, ...]: every drone's trajectory a row of its
    own, so minibatches draw drones from many swarms (``minibatch_unit="drone"``);
    GAE stays per drone trajectory, as before."""

    def split(x):
        x = jnp.swapaxes(x, 1, 2)  # [B, N, T, ...]
        return x.reshape((-1, x.shape[2], 1) + x.shape[3:])

    rows = {
        f.name: split(getattr(batch, f.name))
        for f in dataclasses.fields(batch)
        if f.name != "next_obs" and getattr(batch, f.name) is not None
    }
    nxt = batch.next_obs
    return Batch(**rows, next_obs=nxt.reshape((-1, 1) + nxt.shape[2:]))


def _expand(mask: jax.Array, like: jax.Array) -> jax.Array:
    """[E] mask broadcast against an [E, ...] array."""
    return mask.reshape(mask.shape + (1,) * (like.ndim - mask.ndim))
