"""What each drone of one swarm perceives at a snapshot: the other drones and
the candidate obstacles of its broadphase cell, with offsets and distances.

The same :class:`Surroundings` serves the collision checks, the five
principle vectors and the learned observations, so each distance is computed
once per step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from . import broadphase, neighbours


@struct.dataclass
class Surroundings:
    """Geometry of one swarm at one snapshot.

    Attributes:
      diff: [N, J, 3] ``p_j - p_i`` for J partners (J = N: all drones).
      d2: [N, J] squared drone-drone distances.
      obst_rel: [N, K, 3] ``p_i - c_k`` for the K candidate obstacles.
      obst_d2: [N, K] squared centre distances.
      obst_radius: [N, K] candidate radii.
      obst_valid: [N, K] False on the grid's empty slots.
      partner: None when J = N (column j is drone j), else [N, J] drone
        indices of a neighbour list (N = empty slot).
    """

    diff: jax.Array
    d2: jax.Array
    obst_rel: jax.Array
    obst_d2: jax.Array
    obst_radius: jax.Array
    obst_valid: jax.Array
    partner: jax.Array | None = None


def pair_mask(sur: Surroundings, alive: jax.Array) -> jax.Array:
    """[N, J] pairs of two different alive drones."""
    if sur.partner is None:
        return neighbours.others_alive(alive)
    return neighbours.list_pair_mask(sur.partner, alive)


def partner_values(sur: Surroundings, values: jax.Array) -> jax.Array:
    """Per-drone ``values`` [N, ...] seen from each pair: [N, J, ...] (or broadcastable)."""
    if sur.partner is None:
        return values[None]
    return values[jnp.clip(sur.partner, 0, values.shape[0] - 1)]


def sense(
    pos: jax.Array,
    grid: broadphase.ObstacleGrid,
    centres: jax.Array,
    radii: jax.Array,
    neighbour_list: neighbours.NeighbourList | None = None,
) -> Surroundings:
    """Surroundings of every drone.

    Args:
      pos: [N, 3] positions.
      grid: the field's obstacle grid.
      centres: [M + 1, 3] obstacle centres, the last row the padding obstacle.
      radii: [M + 1] obstacle radii.
      neighbour_list: partners to look at (large swarms); None: all drones.
    """
    if neighbour_list is None:
        diff, d2 = neighbours.pairwise(pos)
        partner = None
    else:
        diff, d2 = neighbours.list_pairs(pos, neighbour_list)
        partner = neighbour_list.partner
    cand = broadphase.candidates(grid, pos)  # [N, K]
    rel = pos[:, None, :] - centres[cand]
    return Surroundings(
        diff=diff,
        d2=d2,
        obst_rel=rel,
        obst_d2=jnp.sum(rel * rel, axis=-1),
        obst_radius=radii[cand],
        obst_valid=cand < centres.shape[0] - 1,
        partner=partner,
    )


def safe_norm(x: jax.Array, axis: int = -1, keepdims: bool = False) -> jax.Array:
    """Euclidean norm whose gradient is finite at zero."""
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def unit_or(x: jax.Array, fallback: jax.Array, eps: float = 1e-12) -> jax.Array:
    """``x / |x|`` along the last axis, or ``fallback`` where ``|x| < eps``."""
    n = safe_norm(x, keepdims=True)
    ok = n >= eps
    return jnp.where(ok, x / jnp.where(ok, n, 1.0), fallback)
