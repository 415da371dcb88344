"""How the PyBullet reference environment observes and steers for an approach.

The shipped approaches have their observations and their steering (SPEC 3.4)
written here a second time, in numpy, from PyBullet's own state: the oracle
that the parity tests hold the JAX code to. They are chosen by the approach's
value (:data:`INDEPENDENT`), never by its name.

Any other approach (a user's) is replayed through its own functions: its
``observe`` and ``steer`` run on a snapshot (a JAX ``SwarmState``) built from
PyBullet's state, the positions and directions read from the bodies and the
principle vectors computed from PyBullet's broadphase. Such an approach's
observation is therefore not independently checked; its moves, contacts and
removals are PyBullet's.
"""

from __future__ import annotations

import math

import numpy as np

from ..task import approaches as approach_defs

EPS = 1e-12


def _unit_or(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = math.sqrt(float(v @ v))
    return v / n if n >= EPS else fallback


# ------------------------------------------------------------- observations
def _members(env, per):
    return per["alive"] & (np.arange(env.n) > 0)


def _obs_per_drone(env, spec, per) -> np.ndarray:
    pos, p = per["pos"], per["principles"]
    off = pos[0] - pos
    dist = np.linalg.norm(off, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(dist > 0, off / np.where(dist > 0, dist, 1.0), 0.0)
    features = {
        "leader_distance": dist,
        "alignment": p[:, 0],
        "cohesion": p[:, 1],
        "separation": p[:, 2],
        "leader_following": p[:, 3],
        "obstacle_avoidance": p[:, 4],
        "leader_unit": unit,
        "velocity": env.world.speed * per["dir"],
        "direction": per["dir"],
        "neighbours": per["neighbours"].reshape(env.n, -1),
        "obstacles": per["obstacles"].reshape(env.n, -1),
    }
    obs = (
        np.concatenate([np.asarray(features[f.name], float).reshape(env.n, f.size) for f in spec.features], axis=1)
        if spec.features
        else np.zeros((env.n, 0))
    )
    return np.where(_members(env, per)[:, None], obs, 0.0)


def _obs_central(env, spec, per) -> np.ndarray:
    pos, p = per["pos"], per["principles"]
    member = _members(env, per)
    dist = np.linalg.norm(pos[0] - pos, axis=1, keepdims=True)
    n_m = max(int(member.sum()), 1)
    near = np.linalg.norm(p[:, 4], axis=1) > 0
    features = {
        "alive_fraction": [member.sum() / (env.n - 1)],
        "mean_leader_distance": [dist[member].sum() / n_m],
        "mean_principles": (p[member].sum(axis=0) / n_m).reshape(-1),
        "near_obstacle_fraction": [near[member].sum() / n_m],
    }
    return np.concatenate([np.asarray(features[f.name], float) for f in spec.features])[None, :]


# ----------------------------------------------------------------- steering
def _each_member(env, per, new_direction) -> np.ndarray:
    """SPEC 3.4 for every alive member (rows of others untouched)."""
    dirs = per["dir"].copy()
    for i in range(1, env.n):
        if per["alive"][i]:
            dirs[i] = new_direction(i, per["dir"][i])
    return dirs


def _weighted(env, per, weights_of) -> np.ndarray:
    return _each_member(
        env, per, lambda i, d: _unit_or(d + sum(weights_of(i)[k] * per["principles"][i, k] for k in range(5)), d)
    )


def _steer_boids(env, action, per):
    return _weighted(env, per, lambda i: action[i])


def _steer_weights(env, action, per):
    lo, hi = approach_defs.WEIGHT_LOW, approach_defs.WEIGHT_HIGH
    return _weighted(env, per, lambda i: np.clip(action[i], lo, hi))


def _steer_central(env, action, per):
    lo, hi = approach_defs.WEIGHT_LOW, approach_defs.WEIGHT_HIGH
    return _weighted(env, per, lambda i: np.clip(action[0], lo, hi))


def _steer_vector(env, action, per):
    return _each_member(env, per, lambda i, d: _unit_or(np.clip(action[i], -1.0, 1.0), d))


def _steer_yawpitch(env, action, per):
    def turn(i, d):
        a = np.clip(action[i], -1.0, 1.0)
        yaw = math.atan2(d[1], d[0]) + a[0] * env.world.turn_rate
        pitch = math.atan2(d[2], math.hypot(d[0], d[1])) + a[1] * env.world.turn_rate
        return [math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)]

    return _each_member(env, per, turn)


#: The shipped approaches' own PyBullet observations and steering, by value.
INDEPENDENT = {
    approach_defs.BOIDS: (_obs_per_drone, _steer_boids),
    approach_defs.WEIGHTS: (_obs_per_drone, _steer_weights),
    approach_defs.CENTRAL: (_obs_central, _steer_central),
    approach_defs.VECTOR1: (_obs_per_drone, _steer_vector),
    approach_defs.VECTOR2: (_obs_per_drone, _steer_vector),
    approach_defs.YAWPITCH: (_obs_per_drone, _steer_yawpitch),
}


# ------------------------------------------------- any other approach (JAX)
def snapshot(env, per):
    """The JAX parameters and a ``SwarmState`` of PyBullet's current state: the
    positions, directions and alive flags read from the bodies, the principle
    vectors PyBullet's broadphase gave (no JAX geometry)."""
    import jax.numpy as jnp

    from ..sim.dynamics import SwarmState
    from ..sim.params import build_params, float_dtype

    if getattr(env, "_jax_params", None) is None:
        env._jax_params = build_params(env.scene, env.path, neighbour_list=False)
    dtype = float_dtype()
    state = SwarmState(
        pos=jnp.asarray(per["pos"], dtype),
        dir=jnp.asarray(per["dir"], dtype),
        alive=jnp.asarray(per["alive"]),
        yaw=jnp.asarray(env.yaw, dtype),
        pitch=jnp.asarray(env.pitch, dtype),
        t=jnp.asarray(env.t, jnp.int32),
        done=jnp.asarray(env.done),
        removed_at=jnp.asarray(env.removed_at, jnp.int32),
        removal_kind=jnp.asarray(env.removal_kind, jnp.int8),
        principles=jnp.asarray(per["principles"], dtype),
    )
    return env._jax_params, state


def observe(env, approach, per) -> np.ndarray:
    """The approach's observation ([N, obs], or [1, obs]) of PyBullet's state."""
    spec = approach_defs.get(approach)
    if spec in INDEPENDENT:
        return INDEPENDENT[spec][0](env, spec, per)
    params, state = snapshot(env, per)
    return np.asarray(spec.observe(params, state), np.float64)


def steer(env, approach, action, per) -> np.ndarray:
    """New member directions [N, 3] for ``action`` (rows of the leader and of
    removed drones: their current directions)."""
    spec = approach_defs.get(approach)
    action = np.asarray(action, dtype=np.float64)
    if spec in INDEPENDENT:
        return INDEPENDENT[spec][1](env, action, per)
    import jax.numpy as jnp

    params, state = snapshot(env, per)
    # SPEC 3.4 on the steer's output, as in JAX (a copy: written below)
    dirs = np.array(
        approach_defs.as_directions(spec.steer(params, state, jnp.asarray(action, state.pos.dtype)), state.dir),
        np.float64,
    )
    keep = ~_members(env, per)
    dirs[keep] = per["dir"][keep]
    return dirs
