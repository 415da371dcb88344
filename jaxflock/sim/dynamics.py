"""The synchronous step of SPEC 3 for one swarm, as pure functions.

``step(params, state, member_dirs)`` advances one swarm by one step. Batching
over environments is done once, by ``jax.vmap`` in :mod:`jaxflock.task.env`.

Order inside a step: (1) the leader reads its action code and turns; every
member's new direction was computed by the caller from the snapshot at t;
(2) alive drones move by ``speed * d'``; (3) collisions at the new positions
remove drones (kind: drone-drone over obstacle over floor; a member that
touches the leader is removed, the leader never by a member, SPEC 3.8); (4) the principle
vectors of the new snapshot are computed and cached in the state, sharing the
distances of step (3).

A finished episode (``done``) is frozen: stepping it changes nothing (its
principle vectors are recomputed from the unchanged snapshot).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from ..native import kernels
from . import contacts, neighbours
from . import rules as rule_sets
from .broadphase import ObstacleGrid
from .neighbours import ListSpec, NeighbourList
from .perception import sense
from .principles import principle_vectors
from .rules import DRONE, FLOOR, KIND_NAMES, NONE, OBSTACLE  # noqa: F401 (re-exported)

#: Removal kinds, as recorded in ``SwarmState.removal_kind`` (defined with the rule sets).
__all__ = ["DRONE", "FLOOR", "KIND_NAMES", "NONE", "OBSTACLE"]


@struct.dataclass
class EnvParams:
    """Everything a step reads that does not change during an episode.

    Attributes:
      starts: [N, 3] start positions, translated so row 0 is the path start.
      centres: [M + 1, 3] obstacle centres; the last row is a far-away
        padding obstacle that fills empty grid slots.
      radii: [M + 1] obstacle radii (0 for the padding obstacle).
      grid: static obstacle grid over the field.
      codes: [T] int32 leader action codes (padded with 0 past path_len).
      path_len: int32, number of valid codes.
      path_pos: [T + 1, 3] leader positions along the path (float64 on the
        host, cast), for starting an episode part-way along it.
      path_yaw, path_pitch: [T + 1] leader angles along the path.
      speed, turn_rate, perception_radius, drone_radius: scalars (SPEC 1).
      n_obstacles: int32, the real obstacle count (padding excluded).
      list_spec: static; None for all-pairs neighbours, else the sizes of
        the neighbour list (large swarms).
      rules: static; the :class:`~jaxflock.sim.rules.Rules` (SPEC 3's by default;
        ``Rules.paper()`` SPEC 7's): contacts, update and avoidance, the one
        place a step's contact model is chosen.
      step_kernel: static; step with the CPU step kernel where it applies
        (:mod:`jaxflock.native.step_kernel`). Static, so programs with and without it
        are compiled and cached apart.
    """

    starts: jax.Array
    centres: jax.Array
    radii: jax.Array
    grid: ObstacleGrid
    codes: jax.Array
    path_len: jax.Array
    path_pos: jax.Array
    path_yaw: jax.Array
    path_pitch: jax.Array
    speed: jax.Array
    turn_rate: jax.Array
    perception_radius: jax.Array
    drone_radius: jax.Array
    n_obstacles: jax.Array
    list_spec: ListSpec | None = struct.field(pytree_node=False, default=None)
    step_kernel: bool = struct.field(pytree_node=False, default=False)
    rules: rule_sets.Rules = struct.field(pytree_node=False, default=rule_sets.DEFAULT)

    @property
    def n_drones(self) -> int:
        return int(self.starts.shape[-2])


@struct.dataclass
class SwarmState:
    """The evolving state of one swarm.

    Attributes:
      pos: [N, 3] positions; row 0 is the leader.
      dir: [N, 3] unit directions.
      alive: [N] bool.
      yaw, pitch: the leader's angles (rad).
      t: int32, index of the next path code (= steps flown since the path start).
      done: bool, the episode has ended (path used up, or the leader hit the
        floor or an obstacle; members never end it, SPEC 3.7).
      removed_at: [N] int32, step index t at which the drone was removed, -1 if alive.
      removal_kind: [N] int8, NONE / FLOOR / OBSTACLE / DRONE.
      principles: [N, 5, 3] principle vectors at this snapshot (cached).
      neighbours: the neighbour list (large swarms), or None (all pairs).
    """

    pos: jax.Array
    dir: jax.Array
    alive: jax.Array
    yaw: jax.Array
    pitch: jax.Array
    t: jax.Array
    done: jax.Array
    removed_at: jax.Array
    removal_kind: jax.Array
    principles: jax.Array
    neighbours: NeighbourList | None = None

    def velocity(self, params: EnvParams) -> jax.Array:
        """[N, 3] velocities ``speed * dir``."""
        return params.speed * self.dir


def heading(yaw, pitch) -> jax.Array:
    """Unit direction ``(cos p cos y, cos p sin y, sin p)`` (SPEC 3.1)."""
    cp = jnp.cos(pitch)
    return jnp.stack([cp * jnp.cos(yaw), cp * jnp.sin(yaw), jnp.sin(pitch)], axis=-1)


def leader_turn(yaw, pitch, code, turn_rate):
    """Apply one action code to the leader's angles, modulo 2*pi."""
    two_pi = jnp.asarray(2 * jnp.pi, dtype=yaw.dtype)
    dyaw = jnp.where(code == 4, 1.0, jnp.where(code == 2, -1.0, 0.0)).astype(yaw.dtype)
    dpitch = jnp.where(code == 1, 1.0, jnp.where(code == 3, -1.0, 0.0)).astype(yaw.dtype)
    # the modulo only where the angle changed, so an unchanged angle stays bit-identical
    yaw = jnp.where(dyaw != 0, jnp.mod(yaw + dyaw * turn_rate, two_pi), yaw)
    pitch = jnp.where(dpitch != 0, jnp.mod(pitch + dpitch * turn_rate, two_pi), pitch)
    return yaw, pitch


def make_state(params: EnvParams, pos, dir, alive, yaw, pitch, t, removed_at=None, removal_kind=None) -> SwarmState:
    """A consistent state from raw arrays (its principle vectors computed)."""
    dtype = params.speed.dtype
    pos = jnp.asarray(pos, dtype)
    dir = jnp.asarray(dir, dtype)
    alive = jnp.asarray(alive, bool)
    n = pos.shape[0]
    if removed_at is None:
        removed_at = jnp.where(alive, -1, 0).astype(jnp.int32)
    if removal_kind is None:
        removal_kind = jnp.zeros(n, jnp.int8)
    t = jnp.asarray(t, jnp.int32)
    nl = None if params.list_spec is None else neighbours.build_list(pos, alive, params.list_spec, t)
    sur = sense(pos, params.grid, params.centres, params.radii, nl)
    return SwarmState(
        pos=pos,
        dir=dir,
        alive=alive,
        yaw=jnp.asarray(yaw, dtype),
        pitch=jnp.asarray(pitch, dtype),
        t=t,
        done=~alive[0] | (t >= params.path_len),
        removed_at=jnp.asarray(removed_at, jnp.int32),
        removal_kind=jnp.asarray(removal_kind, jnp.int8),
        principles=principle_vectors(
            sur, pos, params.speed * dir, alive, params.perception_radius, avoid=params.rules.avoidance
        ),
        neighbours=nl,
    )


def reset(params: EnvParams, start_step=0, offsets: jax.Array | None = None) -> SwarmState:
    """The start state: every drone alive, heading like the leader.

    Args:
      start_step: path step the episode starts at (0 = the path's start);
        the leader is placed at its pose there and the swarm around it.
      offsets: [N, 3] member positions relative to the leader; default the
        scene's own layout.
    """
    k = jnp.asarray(start_step, jnp.int32)
    yaw, pitch = params.path_yaw[k], params.path_pitch[k]
    n = params.starts.shape[0]
    direction = jnp.broadcast_to(heading(yaw, pitch), (n, 3))
    if offsets is None:
        # at step 0 take the scene's starts as they are, so reference scenes stay bit-exact
        pos = jnp.where(k == 0, params.starts, params.path_pos[k] + (params.starts - params.starts[0]))
    else:
        offsets = jnp.asarray(offsets, params.starts.dtype).at[0].set(0.0)
        pos = params.path_pos[k] + offsets
    return make_state(params, pos, direction, jnp.ones(n, bool), yaw, pitch, k)


def member_terms(
    params: EnvParams,
    pos: jax.Array,
    vel: jax.Array,
    alive: jax.Array,
    moving: jax.Array,
    nl: NeighbourList | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Steps (3) and (4) at the new positions: removal kinds [N] int8 of the
    moving drones, and the principle vectors [N, 5, 3] of the survivors.

    When ``params.step_kernel`` asks for it, for float32 all-pairs swarms on a
    CPU device, the step kernel computes both in one call (:mod:`jaxflock.native.kernels`).
    """
    return kernels.member_terms(
        params,
        pos,
        vel,
        alive,
        moving,
        nl,
        reference=lambda: member_terms_reference(params, pos, vel, alive, moving, nl),
        avoidance=params.rules.avoidance,
    )


def member_terms_reference(params: EnvParams, pos, vel, alive, moving, nl=None):
    """:func:`member_terms` in JAX (the definition; any device, dtype and neighbour mode)."""
    sur = sense(pos, params.grid, params.centres, params.radii, nl)
    kind = contacts.sphere_kinds(params.drone_radius, sur, pos, moving)
    # written as the step always wrote it (alive & ~hit): XLA fuses `kind == NONE` otherwise
    # and its reassociated sums then round differently, changing committed trajectories
    return kind, principle_vectors(
        sur, pos, vel, alive & ~(kind != NONE), params.perception_radius, avoid=params.rules.avoidance
    )


def step(params: EnvParams, state: SwarmState, member_dirs: jax.Array) -> tuple[SwarmState, jax.Array]:
    """One synchronous step of one swarm (:func:`jaxflock.sim.update.advance` steps under any rules).

    Args:
      params: the scene, path and constants.
      state: the snapshot at step t.
      member_dirs: [N, 3] new unit directions of the members, computed from
        ``state`` (row 0, the leader, is ignored: the path steers it).
    Returns:
      The state at t + 1 and the removal kinds [N] int8 of this step.
    """
    if params.rules.update != "synchronous":
        raise ValueError("a sequential update needs the steering, not directions: use jaxflock.sim.update.advance")
    n = state.pos.shape[0]
    # A finished episode stays as it is: nobody moves, the leader does not
    # turn and the clock stops. Masking does this at the cost of a few
    # selects; a select over the whole state would double the step's cost.
    active = ~state.done
    moving = state.alive & active
    code = params.codes[jnp.clip(state.t, 0, params.codes.shape[0] - 1)]
    turned_yaw, turned_pitch = leader_turn(state.yaw, state.pitch, code, params.turn_rate)
    yaw = jnp.where(active, turned_yaw, state.yaw)
    pitch = jnp.where(active, turned_pitch, state.pitch)
    is_leader = (jnp.arange(n) == 0)[:, None]
    new_dir = jnp.where(is_leader, heading(yaw, pitch)[None, :], member_dirs.astype(state.dir.dtype))
    new_dir = jnp.where(moving[:, None], new_dir, state.dir)
    pos = jnp.where(moving[:, None], state.pos + params.speed * new_dir, state.pos)

    t = state.t + active.astype(state.t.dtype)
    nl = state.neighbours
    if params.list_spec is not None:
        nl = neighbours.refresh_list(nl, pos, moving, params.list_spec, t)
    if rule_sets.sphere_default(params.rules):  # SPEC 3's contacts, under any avoidance
        kind, principles = member_terms(params, pos, params.speed * new_dir, state.alive, moving, nl)
    else:
        sur = sense(pos, params.grid, params.centres, params.radii, nl)
        kind = contacts.removal_kinds(params.rules, params, sur, pos, new_dir, yaw, pitch, moving)
        alive_after = state.alive & (kind == NONE)
        principles = principle_vectors(
            sur, pos, params.speed * new_dir, alive_after, params.perception_radius, avoid=params.rules.avoidance
        )
    hit = kind != NONE
    alive = state.alive & ~hit
    new = SwarmState(
        pos=pos,
        dir=new_dir,
        alive=alive,
        yaw=yaw,
        pitch=pitch,
        t=t,
        done=state.done | hit[0] | (t >= params.path_len),
        removed_at=jnp.where(hit, state.t, state.removed_at),
        removal_kind=jnp.where(hit, kind, state.removal_kind),
        principles=principles,
        neighbours=nl,
    )
    return new, kind


def leader_distance(state: SwarmState) -> tuple[jax.Array, jax.Array]:
    """Distance of each member to the leader [N] (0 for the leader), and the
    member mask [N] of members alive."""
    dist = jnp.sqrt(jnp.sum((state.pos - state.pos[0]) ** 2, axis=-1))
    return dist, neighbours.alive_members(state.alive)


def mean_leader_distance(state: SwarmState) -> tuple[jax.Array, jax.Array]:
    """Mean |p_L - p_i| over the alive members (0 when none is alive), and
    their count: SPEC 6's per-step leader distance."""
    dist, member = leader_distance(state)
    n_m = jnp.sum(member)
    return jnp.where(n_m > 0, jnp.sum(jnp.where(member, dist, 0.0)) / jnp.maximum(n_m, 1), 0.0), n_m
