"""The five principle vectors of SPEC 3.3, for every member of one swarm.

All come from one snapshot. Rows of the leader and of removed drones are 0.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import neighbours
from .perception import Surroundings, pair_mask, partner_values, safe_norm, unit_or
from .rules import FLOOR_BASES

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


def _away(rel: jax.Array, dist: jax.Array, near: jax.Array, radius) -> jax.Array:
    """``sum rel / d * (R - d) / R`` over the ``near`` bodies: [..., B, 3] -> [..., 3]."""
    weight = jnp.where(near, (radius - dist) / (radius * jnp.where(near, dist, 1.0)), 0.0)
    return jnp.sum(weight[..., None] * rel, axis=-2)


def avoidance(
    sur: Surroundings, radius, mode: str = "obstacles", drones: jax.Array | None = None, pos: jax.Array | None = None
) -> jax.Array:
    """Unit avoidance vector [N, 3] of SPEC 3.3 (0 where nothing is within R).

    ``a = sum (p - x) / d * (R - d) / R`` over the bodies x with ``0 < d < R``:
    the candidate obstacles' centres; with ``mode`` ``"drones"`` also the
    drones of the ``drones`` mask [N, J] (the other alive drones), and with
    ``"bodies"`` also the floor bodies' base positions
    (:data:`~jaxflock.sim.rules.FLOOR_BASES`, needs ``pos`` [N, 3]). A body
    exactly at the drone (d = 0) has no direction and adds nothing. The
    obstacles' sum comes first and alone in mode ``"obstacles"``, so that mode
    is the pre-amendment vector bit for bit.
    """
    dist = safe_norm(sur.obst_rel)
    a = _away(sur.obst_rel, dist, sur.obst_valid & (dist < radius) & (dist > 0), radius)
    if mode in ("drones", "bodies"):
        away = -sur.diff  # p_i - p_j
        positive = sur.d2 > 0
        d = jnp.where(positive, jnp.sqrt(jnp.where(positive, sur.d2, 1.0)), 0.0)  # finite gradient at 0
        a = a + _away(away, d, drones & (d < radius) & (d > 0), radius)
    if mode == "bodies":
        bases = jnp.asarray(FLOOR_BASES, sur.obst_rel.dtype)
        rel = pos[:, None, :] - bases[None]
        d = safe_norm(rel)
        a = a + _away(rel, d, (d < radius) & (d > 0), radius)
    return unit_or(a, jnp.zeros_like(a))


def principle_vectors(
    sur: Surroundings, pos: jax.Array, vel: jax.Array, alive: jax.Array, radius, *, avoid: str
) -> jax.Array:
    """The five vectors ``[ali, coh, sep, lead, avo]`` of every drone, [N, 5, 3].

    Args:
      sur: surroundings at the snapshot.
      pos: [N, 3] positions; row 0 the leader.
      vel: [N, 3] velocities.
      alive: [N] bool.
      radius: perception radius R.
      avoid: what avoidance steers from, the rule set's ``avoidance``.
    """
    count, sum_diff, sum_vel = neighbour_sums(sur, vel, alive, radius)
    has = (count > 0)[:, None]
    inv = jnp.where(has, 1.0 / jnp.where(has, count[:, None], 1.0), 0.0)
    ali = jnp.where(has, sum_vel * inv - vel, 0.0)
    coh = sum_diff * inv  # mean(p_j) - p_i, from the offsets for precision
    sep = -sum_diff
    lead = pos[0][None, :] - pos
    avo = avoidance(sur, radius, avoid, pair_mask(sur, alive), pos)
    out = jnp.stack([ali, coh, sep, lead, avo], axis=1)
    return jnp.where(neighbours.alive_members(alive)[:, None, None], out, 0.0)
