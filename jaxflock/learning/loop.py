"""The host loop of a training run: the device mesh, placing state on it, and
:func:`fit`, which runs a :class:`~jaxflock.learning.ppo.Trainer`'s iterations
K per host call.

Environments are sharded over all devices with ``jax.sharding``
(``num_envs`` must divide by the device count), the devices of every process
in a multi-process run (:mod:`jaxflock.learning.distributed`); everything
else is replicated.
"""

from __future__ import annotations

import functools
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ..sim.dynamics import EnvParams
from ..task.env import NeighbourOverflowError
from . import distributed
from .config import PPOConfig
from .ppo import Trainer, TrainState


class TrainingDiverged(ValueError):
    """A loss, a metric or a parameter of a training run became NaN or infinite:
    the run stopped at that iteration, and nothing after the last checkpoint was saved."""


@jax.jit
def _all_finite(tree) -> jax.Array:
    leaves = [
        jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


def check_finite(metrics: dict, state: TrainState, first: int, n: int) -> None:
    """Stop at the first of a chunk's ``n`` iterations (numbered from ``first``
    + 1) whose metrics are not all finite, or at the chunk's last if only the
    parameters or the observation statistics are not: one line names it."""
    bad = None
    for name in sorted(metrics):
        rows = ~np.isfinite(np.asarray(metrics[name], dtype=np.float64)).reshape(-1, n).all(axis=0)
        if rows.any() and (bad is None or int(np.argmax(rows)) < bad[0]):
            bad = (int(np.argmax(rows)), f"its {name}")
    if bad is None and not bool(np.asarray(distributed.to_host(_all_finite((state.params, state.normalizer))))):
        bad = (n - 1, "a network parameter or observation statistic")
    if bad is not None:
        raise TrainingDiverged(
            f"training stopped at iteration {first + bad[0] + 1}: {bad[1]} is not finite (NaN or infinity); "
            "the checkpoints saved before it are kept, nothing after"
        )


def device_mesh(devices=None) -> Mesh:
    """A 1-D mesh ``env`` over ``devices`` (default: every device of every process)."""
    return Mesh(np.asarray(list(devices) if devices is not None else jax.devices()), ("env",))


def place(tree, mesh: Mesh, env_axis: int | None):
    """Shard ``tree``'s arrays along ``env_axis`` over the mesh (None, or
    arrays with fewer axes: replicated)."""

    def put(x):
        x = jnp.asarray(x)
        parts = [None] * x.ndim
        if env_axis is not None and x.ndim > env_axis:
            parts[env_axis] = "env"
        sharding = NamedSharding(mesh, PartitionSpec(*parts))
        if x.sharding == sharding:
            return x
        if not sharding.is_fully_addressable:  # other processes' devices: each process holds the whole value
            return distributed.global_array(distributed.to_host(x), sharding)
        return jax.device_put(x, sharding)

    return jax.tree_util.tree_map(put, tree)


def place_state(state: TrainState, mesh: Mesh, seeds: bool = False) -> TrainState:
    """Environment state sharded over the mesh, everything else replicated."""
    lead = 1 if seeds else 0
    env_state = place(state.env_state, mesh, lead)
    rest = place(state.replace(env_state=None), mesh, None)
    return rest.replace(env_state=env_state)


def init_state(train: Trainer, keys, env_params, mesh: Mesh, seeds: bool = False) -> TrainState:
    """``train.init`` under jit (vmapped over seeds), placed on the mesh."""
    fn = jax.vmap(train.init) if seeds else train.init
    return place_state(jax.jit(fn)(keys, env_params), mesh, seeds)


def fit(
    train: Trainer,
    state: TrainState,
    env_params: EnvParams,
    chunk: int = 10,
    mesh: Mesh | None = None,
    seeds: bool = False,
    on_chunk: Callable[[TrainState, dict, float, int], None] | None = None,
) -> TrainState:
    """Run ``train``'s iterations from ``state`` to ``cfg.num_iterations``.

    ``chunk`` iterations run per host call, in one compiled ``lax.scan``;
    chunks are aligned to multiples of ``chunk`` (so a resumed run runs the
    same programs as an uninterrupted one). After each chunk the sticky
    overflow flag is checked and ``on_chunk(state, metrics, seconds, n)`` is
    called with the chunk's metrics ([n] arrays, [S, n] with ``seeds``) and
    its wall time, compile excluded. A chunk whose losses, metrics or
    parameters are not all finite raises :class:`TrainingDiverged` before
    ``on_chunk`` sees it, so no checkpoint holds it.
    """
    cfg = train.cfg
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    mesh = mesh or device_mesh()
    state = place_state(state, mesh, seeds)
    env_params = place(env_params, mesh, 1 if seeds else 0)
    it = iteration_of(state)
    compiled: dict[int, Any] = {}
    while it < cfg.num_iterations:
        n = min(chunk - it % chunk, cfg.num_iterations - it)
        if n not in compiled:  # compiled ahead of the timing
            fn = functools.partial(train.iterations, n=n)
            fn = jax.vmap(fn) if seeds else fn
            compiled[n] = jax.jit(fn, donate_argnums=(0,)).lower(state, env_params).compile()
        t0 = time.perf_counter()
        state, metrics = compiled[n](state, env_params)
        metrics = distributed.to_host(metrics)
        seconds = time.perf_counter() - t0
        if bool(np.any(distributed.to_host(state.overflow))):
            raise NeighbourOverflowError(
                "a training swarm outgrew its neighbour list; use fewer drones or build the environment "
                "parameters with a larger list_spec"
            )
        check_finite(metrics, state, it, n)
        it += n
        if on_chunk is not None:
            on_chunk(state, metrics, seconds, n)
    return state


def iteration_of(state: TrainState) -> int:
    """Iterations trained so far (of the first seed), on every process."""
    return int(np.asarray(distributed.to_host(state.iteration)).reshape(-1)[0])


def drone_steps(cfg: PPOConfig, state: TrainState) -> int:
    """Member drone-steps trained so far (a Python int: it cannot wrap)."""
    return iteration_of(state) * cfg.drone_steps_per_iteration


def seed_state(state: TrainState, k: int) -> TrainState:
    """Seed k of a state trained with seeds side by side."""
    return jax.tree_util.tree_map(lambda x: x[k], state)


def stack_states(states: list[TrainState]) -> TrainState:
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)
