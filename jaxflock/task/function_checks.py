"""A user's functions checked once, on one swarm's shapes, where they enter: an
approach's ``observe``, ``steer`` and ``truncation``, a reward and a
truncation of the learning environment. Each is evaluated abstractly
(``jax.eval_shape``: no arithmetic, nothing added to the compiled program)
on the swarm's shapes when a step or a reset is traced, and a wrong shape or
dtype, or a function that fails on them, is one ValueError naming the
function, the shape it must return and the one it returned, instead of a
failure deep inside JAX, brax or XLA.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..sim.dynamics import EnvParams, SwarmState


def _abstract(tree):
    # shapes and dtypes only: concrete arrays and a trace's values alike, nothing staged
    return jax.tree_util.tree_map(
        lambda x: x if isinstance(x, jax.ShapeDtypeStruct) else jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x)),
        tree,
    )


def evaluated(what: str, fn, *args):
    """``fn(*args)``'s output shapes and dtypes, or one ValueError naming ``what``."""
    try:
        return jax.eval_shape(fn, *_abstract(args))
    except Exception as err:  # the user's code may raise anything; say which function, keep the first line
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{what} failed on one swarm's shapes: {type(err).__name__}: {first}") from None


def expect(what: str, out, shape: tuple[int, ...], kind: str) -> None:
    """``out`` is one array of ``shape`` whose dtype is of ``kind`` ("float" or "bool")."""
    if not isinstance(out, jax.ShapeDtypeStruct):
        raise ValueError(f"{what} must return one array of shape {shape}, got {type(out).__name__}")
    if tuple(out.shape) != tuple(shape):
        raise ValueError(f"{what} must return shape {shape}, got {tuple(out.shape)}")
    ok = jnp.issubdtype(out.dtype, jnp.floating) if kind == "float" else out.dtype == jnp.bool_
    if not ok:
        raise ValueError(f"{what} must return {kind} values, got dtype {out.dtype}")


def check_approach(approach, params: EnvParams, state: SwarmState) -> None:
    """The approach's ``observe`` gives [N, obs] ([1, obs] per swarm), its
    ``steer`` [N, 3] directions from an action of its size, and its own
    ``truncation`` (if any) one bool."""
    n = state.pos.shape[0]
    rows = n if approach.per_drone else 1
    name = f"approach {approach.name!r}"
    obs = evaluated(f"{name}: observe(params, state)", approach.observe, params, state)
    expect(f"{name}: observe(params, state)", obs, (rows, approach.obs_size), "float")
    action = jax.ShapeDtypeStruct((rows, approach.action_size), state.pos.dtype)
    dirs = evaluated(f"{name}: steer(params, state, action)", approach.steer, params, state, action)
    expect(f"{name}: steer(params, state, action)", dirs, (n, 3), "float")
    if approach.truncation is not None:
        stop = evaluated(f"{name}: truncation(params, state)", approach.truncation, params, state)
        expect(f"{name}: truncation(params, state)", stop, (), "bool")


def check_reward(reward, truncation, params: EnvParams, state: SwarmState) -> None:
    """A reward ``(before, after, kinds, params) -> [N]`` float and a
    truncation ``(params, state) -> bool``."""
    n = state.pos.shape[0]
    kinds = jax.ShapeDtypeStruct((n,), jnp.int8)
    what = f"reward {getattr(reward, '__name__', reward)!r}"
    out = evaluated(f"{what} (before, after, kinds, params)", reward, state, state, kinds, params)
    expect(f"{what} (before, after, kinds, params)", out, (n,), "float")
    what = f"truncation {getattr(truncation, '__name__', truncation)!r}"
    stop = evaluated(f"{what} (params, state)", truncation, params, state)
    expect(f"{what} (params, state)", stop, (), "bool")


def check_policy_value(policy) -> None:
    """A policy is a pytree (``flax.struct.dataclass``) with an ``approach``
    and an ``act(obs, key)``, whose leaves are arrays (it is a jitted
    function's argument): one ValueError naming what is not."""
    what = f"policy {type(policy).__name__}"
    if policy is None or not hasattr(policy, "approach") or not callable(getattr(policy, "act", None)):
        raise ValueError(
            f"{what if policy is not None else 'policy None'} must have an approach and an act(obs, key) "
            "(e.g. jaxflock.BoidsPolicy.option(2), a loaded model, or your own flax.struct.dataclass)"
        )
    for leaf in jax.tree_util.tree_leaves(policy):
        if not isinstance(leaf, (jax.Array, np.ndarray, np.generic, int, float, bool)):
            raise ValueError(
                f"{what} must be a pytree whose leaves are arrays (a flax.struct.dataclass, with "
                f"non-array fields marked pytree_node=False); it holds a {type(leaf).__name__}"
            )


def check_policy_actions(policy, approach, obs, key) -> None:
    """``policy.act(obs, key)`` gives [rows, action_size] float actions for
    [rows, obs_size] observations (checked on shapes)."""
    name = f"policy {type(policy).__name__} of approach {approach.name!r}"
    out = evaluated(f"{name}: act(obs, key)", policy.act, obs, key)
    expect(f"{name}: act(obs, key)", out, (obs.shape[0], approach.action_size), "float")
