"""The sequential update of SPEC 7, for one swarm: drones one after another
in index order, leader first, each seeing the earlier drones' new positions.

One step is a ``lax.scan`` over the drones. Drone i, if alive:

1. steers from the current positions of the others: its own principle
   vectors are recomputed there (removed drones of this step are parked at
   :data:`jaxflock.sim.rules.PARK` with zero velocity and still seen), and the
   approach's ``steer`` turns the step's action into its new direction (the
   leader turns by its path code);
2. is tested for contacts at its position *before* it moves, against the
   others' current bodies (:func:`jaxflock.sim.contacts.contact_of_one`);
3. if removed, is parked (with its partners under removal ``both``);
   otherwise moves by ``speed * d``, its body taking the new pose at once.

Actions are chosen once per step, from the snapshot at its start (the
observation a learner records); only steering, moves and contacts are
sequential. For boids, whose actions do not depend on the observation, this
is exactly the paper's loop. Removed drones leave the swarm at the step's end
and are kept at the position where they were removed.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from ..native import kernels
from . import broadphase, contacts
from .dynamics import DRONE, NONE, EnvParams, SwarmState, heading, leader_turn
from .perception import Surroundings, sense
from .principles import avoidance, principle_vectors
from .rules import PARK


def sense_one(params: EnvParams, pos: jax.Array, i) -> Surroundings:
    """Drone i's surroundings as a one-row :class:`Surroundings` (row i of
    :func:`~jaxflock.sim.perception.sense`, without the other rows' work)."""
    p = pos[i]
    cand = broadphase.candidates(params.grid, p[None])  # [1, K]
    rel = p[None, None, :] - params.centres[cand]
    diff = (pos - p)[None]
    return Surroundings(
        diff=diff,
        d2=jnp.sum(diff * diff, axis=-1),
        obst_rel=rel,
        obst_d2=jnp.sum(rel * rel, axis=-1),
        obst_radius=params.radii[cand],
        obst_valid=cand < params.centres.shape[0] - 1,
    )


def principles_of_one(params: EnvParams, sur: Surroundings, pos, vel, alive, i) -> jax.Array:
    """Drone i's five principle vectors [5, 3] (SPEC 3.3) from its one-row
    surroundings; zero for the leader and for a removed drone."""
    idx = jnp.arange(pos.shape[0])
    radius = params.perception_radius
    mask = alive & (idx != i) & (sur.d2[0] < radius * radius)
    maskf = mask.astype(vel.dtype)[:, None]
    count = jnp.sum(maskf)
    sum_diff = jnp.sum(maskf * sur.diff[0], axis=0)
    sum_vel = jnp.sum(maskf * vel, axis=0)
    has = count > 0
    inv = jnp.where(has, 1.0 / jnp.where(has, count, 1.0), 0.0)
    ali = jnp.where(has, sum_vel * inv - vel[i], 0.0)
    avo = avoidance(sur, radius, params.rules.avoidance, mask[None], pos[i][None])[0]
    out = jnp.stack([ali, sum_diff * inv, -sum_diff, pos[0] - pos[i], avo])
    return jnp.where(alive[i] & (i > 0), out, 0.0)


def step(params: EnvParams, state: SwarmState, steer: Callable[[SwarmState], jax.Array]):
    """One sequential step of one swarm.

    Args:
      steer: ``state -> [N, 3]`` new unit directions of the members from a
        state's principle vectors and directions (row i is used for drone i).
        A steering that also has ``kernel_form(state) -> (weights [N, 5] or
        None, directions [N, 3] or None)`` (weights on the principle vectors,
        or directions fixed at the snapshot) can run in the CPU sequential
        kernel when ``params.step_kernel`` asks for it
        (:func:`jaxflock.native.kernels.sequential_step`).
    Returns:
      The state at t + 1 and the removal kinds [N] int8 of this step.
    """
    active = ~state.done
    code = params.codes[jnp.clip(state.t, 0, params.codes.shape[0] - 1)]
    turned_yaw, turned_pitch = leader_turn(state.yaw, state.pitch, code, params.turn_rate)
    yaw = jnp.where(active, turned_yaw, state.yaw)
    pitch = jnp.where(active, turned_pitch, state.pitch)
    leader_dir = heading(yaw, pitch)
    pos, dir, kind, principles = kernels.sequential_step(
        params,
        state,
        steer,
        leader_dir,
        jnp.stack([state.yaw, state.pitch, yaw, pitch]),
        active,
        reference=lambda: step_reference(params, state, steer, yaw, pitch, leader_dir, active),
    )
    removed = kind != NONE
    alive = state.alive & ~removed
    t = state.t + active.astype(state.t.dtype)
    new = SwarmState(
        pos=pos,
        dir=dir,
        alive=alive,
        yaw=yaw,
        pitch=pitch,
        t=t,
        done=state.done | removed[0] | (t >= params.path_len),
        removed_at=jnp.where(removed, state.t, state.removed_at),
        removal_kind=jnp.where(removed, kind, state.removal_kind),
        principles=principles,
        neighbours=None,
    )
    return new, kind


def step_reference(params: EnvParams, state: SwarmState, steer, yaw, pitch, leader_dir, active):
    """The drones' loop of :func:`step` in JAX (the definition): new positions
    [N, 3], directions [N, 3], removal kinds [N] int8 and the survivors'
    principle vectors [N, 5, 3] at the new positions."""
    rules = params.rules
    n = state.pos.shape[0]
    park = jnp.asarray(PARK, state.pos.dtype)
    vel0 = jnp.where(state.alive[:, None], params.speed * state.dir, 0.0)
    idx = jnp.arange(n)

    def one(carry, i):
        pos, dir, vel, removed, kind, removed_pos, body_yaw, body_pitch = carry
        moving = state.alive[i] & active & ~removed[i]
        sur = sense_one(params, pos, i)
        principles = state.principles.at[i].set(principles_of_one(params, sur, pos, vel, state.alive, i))
        # the state as drone i sees it: the leader's angles already turned (its body's, for the
        # boxes, change when it moves); the other rows of the principles are the step's snapshot
        work = state.replace(pos=pos, dir=dir, yaw=yaw, pitch=pitch, principles=principles)
        new_dir = jnp.where(i == 0, leader_dir, steer(work)[i].astype(dir.dtype))
        others = state.alive & ~removed & (idx != i)
        k, partners = contacts.contact_of_one(rules, params, i, sur, pos, dir, body_yaw, body_pitch, others)
        hit = moving & (k != NONE)
        # a protected leader is not removed, but the members touching it are
        gone = (partners & moving) | ((idx == i) & hit)
        kind = jnp.where(gone & (idx == i), k, jnp.where(gone, jnp.int8(DRONE), kind))
        removed_pos = jnp.where(gone[:, None], pos, removed_pos)
        removed = removed | gone
        go = moving & ~hit
        pos = jnp.where(gone[:, None], park, pos.at[i].set(jnp.where(go, pos[i] + params.speed * new_dir, pos[i])))
        dir = dir.at[i].set(jnp.where(go, new_dir, dir[i]))
        vel = jnp.where(gone[:, None], 0.0, vel.at[i].set(jnp.where(go, params.speed * new_dir, vel[i])))
        leader_moved = (i == 0) & go
        body_yaw = jnp.where(leader_moved, yaw, body_yaw)
        body_pitch = jnp.where(leader_moved, pitch, body_pitch)
        return (pos, dir, vel, removed, kind, removed_pos, body_yaw, body_pitch), None

    start = (state.pos, state.dir, vel0, jnp.zeros(n, bool), jnp.zeros(n, jnp.int8), state.pos, state.yaw, state.pitch)
    (pos, dir, _, removed, kind, removed_pos, _, _), _ = jax.lax.scan(one, start, idx)
    pos = jnp.where(removed[:, None], removed_pos, pos)
    alive = state.alive & ~removed
    sur = sense(pos, params.grid, params.centres, params.radii)
    principles = principle_vectors(
        sur, pos, params.speed * dir, alive, params.perception_radius, avoid=params.rules.avoidance
    )
    return pos, dir, kind, principles
