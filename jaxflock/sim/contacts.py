"""Contacts under a rule set (:mod:`jaxflock.sim.rules`), in JAX: SPEC 3's
sphere contacts (one definition each of a drone pair's and a drone-obstacle
touch, used by every rule set with sphere contacts), the drones' broadphase
boxes as PyBullet computes them, the point-in-box query, and the removal
kinds of a synchronous step or of one drone of a sequential step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .perception import pair_mask
from .rules import (
    CONE_LENGTH,
    CONE_RADIUS,
    CONTACT_THRESHOLD,
    CONVEX_MARGIN,
    DRONE,
    FLOOR,
    FLOOR_BOXES,
    FLOOR_Z,
    NONE,
    OBSTACLE,
    QUERY_HALF,
    Rules,
)


def body_angles(dir: jax.Array, yaw, pitch) -> tuple[jax.Array, jax.Array]:
    """The Euler angles (a, b) of each drone's body, [N] each (SPEC 7): the
    body is ``getQuaternionFromEuler([a, 0, b])``; members from their
    direction, ``b = atan2(d_z, d_x)``, ``a = atan2(d_y, hypot(d_x, d_z))``;
    the leader (row 0) from its path angles, ``b = yaw``, ``a = pitch``."""
    b = jnp.arctan2(dir[:, 2], dir[:, 0])
    a = jnp.arctan2(dir[:, 1], jnp.sqrt(dir[:, 0] ** 2 + dir[:, 2] ** 2))
    return a.at[0].set(pitch), b.at[0].set(yaw)


def drone_boxes(pos: jax.Array, a: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Broadphase boxes of the drones' cones: centres [N, 3] and half sizes [N, 3].

    The rotation of Euler angles (a, 0, b) is ``Rz(b) Rx(a)``; the cone's local
    box (centre (L/2, 0, 0), half extents (L/2, r, r) plus the convex margin)
    is transformed as Bullet does (centre rotated, extents by ``|R|``), then
    grown by the contact-breaking threshold.
    """
    ca, sa, cb, sb = jnp.cos(a), jnp.sin(a), jnp.cos(b), jnp.sin(b)
    hx = CONE_LENGTH / 2 + CONVEX_MARGIN
    hr = CONE_RADIUS + CONVEX_MARGIN
    centre = pos + (CONE_LENGTH / 2) * jnp.stack([cb, sb, jnp.zeros_like(cb)], axis=-1)
    half = jnp.stack(
        [
            jnp.abs(cb) * hx + (jnp.abs(sb * ca) + jnp.abs(sb * sa)) * hr,
            jnp.abs(sb) * hx + (jnp.abs(cb * ca) + jnp.abs(cb * sa)) * hr,
            (jnp.abs(sa) + jnp.abs(ca)) * hr,
        ],
        axis=-1,
    )
    return centre, half + CONTACT_THRESHOLD


def point_in_boxes(points: jax.Array, centres: jax.Array, half: jax.Array) -> jax.Array:
    """Whether the query cube (half-size QUERY_HALF) around each point
    overlaps each box, inclusive: [P, B] for points [P, 3], boxes [B, 3]."""
    gap = jnp.abs(points[:, None, :] - centres[None, :, :]) - half[None, :, :]
    return jnp.all(gap <= QUERY_HALF, axis=-1)


def on_floor_boxes(pos: jax.Array, growth: float = 0.0) -> jax.Array:
    """[N] the drone is below FLOOR_Z or its query cube overlaps a floor body
    (its box grown by ``growth`` on every side: :attr:`Rules.static_growth`)."""
    hit = pos[:, 2] < FLOOR_Z
    for lo, hi in FLOOR_BOXES:
        lo = jnp.asarray([v - growth for v in lo], pos.dtype)  # in float64, rounded once
        hi = jnp.asarray([v + growth for v in hi], pos.dtype)
        hit = hit | jnp.all((pos + QUERY_HALF >= lo) & (pos - QUERY_HALF <= hi), axis=-1)
    return hit


# ------------------------------------------------- SPEC 3's sphere contacts
def sphere_touch(d2: jax.Array, drone_radius) -> jax.Array:
    """Two drone spheres of radius r_d touch: squared centre distance ``d2`` below (2 r_d)^2."""
    return d2 < (2 * drone_radius) * (2 * drone_radius)


def sphere_obstacle_hits(sur, drone_radius) -> jax.Array:
    """[N] the drone's sphere overlaps a candidate obstacle's: ``|p - c| < r + r_d``."""
    reach = sur.obst_radius + drone_radius
    return jnp.any(sur.obst_valid & (sur.obst_d2 < reach * reach), axis=-1)


def sphere_kinds(drone_radius, sur, pos: jax.Array, alive: jax.Array) -> jax.Array:
    """Removal kind [N] int8 of each drone alive before a synchronous step
    under SPEC 3's contacts, at the new positions: both drones of a touching
    pair, but the leader (row 0) only by the floor or an obstacle: a member
    touching it is removed with kind DRONE, the leader stays (SPEC 3.6, 3.8)."""
    floor = pos[:, 2] < drone_radius
    obstacle = sphere_obstacle_hits(sur, drone_radius)
    drone = jnp.any(pair_mask(sur, alive) & sphere_touch(sur.d2, drone_radius), axis=1)
    drone = drone & (jnp.arange(pos.shape[0]) > 0)  # never the leader
    kind = jnp.where(drone, DRONE, jnp.where(obstacle, OBSTACLE, jnp.where(floor, FLOOR, NONE)))
    return jnp.where(alive, kind, NONE).astype(jnp.int8)


def obstacle_hits(rules: Rules, sur, drone_radius) -> jax.Array:
    """[N] the drone touches an obstacle: sphere distance, or its centre in the
    cube (grown by :attr:`Rules.static_growth`)."""
    if rules.box_contacts:
        reach = sur.obst_radius[..., None]
        if rules.static_growth:
            reach = reach + rules.static_growth
        inside = jnp.all(jnp.abs(sur.obst_rel) <= reach + QUERY_HALF, axis=-1)
        return jnp.any(sur.obst_valid & inside, axis=-1)
    return sphere_obstacle_hits(sur, drone_radius)


def kind_of(rules: Rules, pos: jax.Array, drone, obstacle, floor) -> jax.Array:
    """Removal kinds from the contact masks: drone over obstacle over floor
    (SPEC 3.6); under box contacts a centre below FLOOR_Z is kind floor first,
    as the paper's code tests it before any box."""
    kind = jnp.where(drone, DRONE, jnp.where(obstacle, OBSTACLE, jnp.where(floor, FLOOR, NONE)))
    if rules.box_contacts:
        kind = jnp.where(pos[:, 2] < FLOOR_Z, FLOOR, kind)
    return kind


def floor_hits(rules: Rules, pos: jax.Array, drone_radius) -> jax.Array:
    if rules.box_contacts:
        return on_floor_boxes(pos, rules.static_growth)
    return pos[:, 2] < drone_radius


def inside_matrix(rules: Rules, pos, dir, yaw, pitch, drone_radius) -> jax.Array:
    """[N, N] ``T[i, j]``: drone i's contact test finds drone j (i != j not masked):
    sphere distance below 2 r_d, or i's centre in j's box."""
    if rules.box_contacts:
        a, b = body_angles(dir, yaw, pitch)
        centres, half = drone_boxes(pos, a, b)
        return point_in_boxes(pos, centres, half)
    diff = pos[None, :, :] - pos[:, None, :]
    return sphere_touch(jnp.sum(diff * diff, axis=-1), drone_radius)


def removal_kinds(rules: Rules, params, sur, pos, dir, yaw, pitch, moving) -> jax.Array:
    """Removal kinds [N] int8 of a synchronous step under ``rules``, at the
    new positions and body poses (the default rules use
    :func:`sphere_kinds` instead; the two agree there).

    Kinds: drone over obstacle over floor (SPEC 3.6); a box contact with
    another drone counts as kind drone (SPEC 7).
    """
    n = pos.shape[0]
    idx = jnp.arange(n)
    pairs = moving[:, None] & moving[None, :] & (idx[:, None] != idx[None, :])
    touch = inside_matrix(rules, pos, dir, yaw, pitch, params.drone_radius) & pairs
    if rules.removal == "both":
        drone = jnp.any(touch | touch.T, axis=1)
    elif rules.box_contacts:
        drone = jnp.any(touch, axis=1)  # the drone whose centre is in the other's box
    else:
        drone = jnp.any(touch & (idx[:, None] < idx[None, :]), axis=1)  # the one tested first
    if rules.leader == "protected":
        # SPEC 3.8: a member touching the leader is removed, the leader is not
        if rules.removal == "one-sided" and rules.contacts == "spheres":
            drone = drone | touch[:, 0]  # the leader, of lowest index, is spared: its partner goes
        drone = drone & (idx > 0)
    obstacle = obstacle_hits(rules, sur, params.drone_radius)
    floor = floor_hits(rules, pos, params.drone_radius)
    kind = kind_of(rules, pos, drone, obstacle, floor)
    return jnp.where(moving, kind, NONE).astype(jnp.int8)


def contact_of_one(rules: Rules, params, i, sur, pos, dir, yaw, pitch, others) -> tuple[jax.Array, jax.Array]:
    """Drone i's contact test in a sequential step, at its position before it
    moves: its removal kind (int8) and the drones [N] bool removed with it
    (removal ``both`` only).

    Args:
      sur: drone i's one-row surroundings at the current positions.
      pos, dir: [N, 3] current positions and directions (earlier drones moved).
      yaw, pitch: the leader body's current angles.
      others: [N] bool, the drones present to be touched (not i, not parked).
    """
    n = pos.shape[0]
    idx = jnp.arange(n)
    if rules.box_contacts:
        a, b = body_angles(dir, yaw, pitch)
        centres, half = drone_boxes(pos, a, b)
        row = point_in_boxes(pos[i][None], centres, half)[0]  # i inside j's box
        col = point_in_boxes(pos, centres[i][None], half[i][None])[:, 0]  # j inside i's box
    else:
        d = pos - pos[i]
        row = col = sphere_touch(jnp.sum(d * d, axis=-1), params.drone_radius)
    row, col = row & others, col & others
    if rules.removal == "both":
        partners = row | col
    elif rules.contacts == "spheres" and rules.leader == "protected":
        # the leader, tested first, is spared: the member it touches goes instead (as synchronously)
        partners = row & (i == 0)
    else:
        partners = jnp.zeros(n, bool)  # the other drone is tested on its own turn (if at all)
    drone = jnp.any(row | partners)
    if rules.leader == "protected":
        drone = drone & (i > 0)
        partners = partners & (idx > 0)
    obstacle = obstacle_hits(rules, sur, params.drone_radius)
    floor = floor_hits(rules, pos[i][None], params.drone_radius)
    kind = kind_of(rules, pos[i][None], drone[None], obstacle, floor)[0]
    return kind.astype(jnp.int8), partners
