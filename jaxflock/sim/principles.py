"""The five principle vectors of SPEC 3.3, for every member of one swarm.

All come from one snapshot. Rows of the leader and of removed drones are 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import neighbours
from .perception import Surroundings, pair_mask, partner_values, safe_norm, unit_or

ALIGNMENT, COHESION, SEPARATION, LEADER, AVOIDANCE = range(5)
NAMES = ("alignment", "cohesion", "separation", "leader_following", "obstacle_avoidance")


def neighbour_sums(sur: Surroundings, vel: jax.Array, alive: jax.Array, radius):
    """Count, sum of offsets and sum of velocities over each drone's neighbours.

    Returns:
      count [N], sum_diff [N, 3] (sum of ``p_j - p_i``), sum_vel [N, 3].
    """
    mask = neighbours.within(sur.d2, pair_mask(sur, alive), radius)
    maskf = mask.astype(vel.dtype)
    count = jnp.sum(maskf, axis=1)
    # elementwise products and sums, not dots: XLA then fuses them and sums in
    # the same order batched or not, so a vmapped step equals a single one bit for bit
    sum_diff = jnp.sum(maskf[:, :, None] * sur.diff, axis=1)
    return count, sum_diff, jnp.sum(maskf[:, :, None] * partner_values(sur, vel), axis=1)


def avoidance(sur: Surroundings, radius) -> jax.Array:
    """Unit obstacle-avoidance vector [N, 3] (0 where no obstacle is within R).

    ``a = sum_k (p - c_k) / d_k * (R - d_k) / R`` over candidates with
    ``d_k < R``; a centre exactly at the drone (d = 0) has no direction and
    adds nothing.
    """
    dist = safe_norm(sur.obst_rel)
    near = sur.obst_valid & (dist < radius) & (dist > 0)
    weight = jnp.where(near, (radius - dist) / (radius * jnp.where(near, dist, 1.0)), 0.0)
    a = jnp.sum(weight[:, :, None] * sur.obst_rel, axis=1)
    return unit_or(a, jnp.zeros_like(a))


def principle_vectors(sur: Surroundings, pos: jax.Array, vel: jax.Array, alive: jax.Array, radius) -> jax.Array:
    """The five vectors ``[ali, coh, sep, lead, avo]`` of every drone, [N, 5, 3].

    Args:
      sur: surroundings at the snapshot.
      pos: [N, 3] positions; row 0 the leader.
      vel: [N, 3] velocities.
      alive: [N] bool.
      radius: perception radius R.
    """
    count, sum_diff, sum_vel = neighbour_sums(sur, vel, alive, radius)
    has = (count > 0)[:, None]
    inv = jnp.where(has, 1.0 / jnp.where(has, count[:, None], 1.0), 0.0)
    ali = jnp.where(has, sum_vel * inv - vel, 0.0)
    coh = sum_diff * inv  # mean(p_j) - p_i, from the offsets for precision
    sep = -sum_diff
    lead = pos[0][None, :] - pos
    avo = avoidance(sur, radius)
    out = jnp.stack([ali, coh, sep, lead, avo], axis=1)
    return jnp.where(neighbours.alive_members(alive)[:, None, None], out, 0.0)
