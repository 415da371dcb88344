"""Drone-drone neighbour geometry of one swarm.

For the swarm sizes of the paper (tens of drones) all pairs are cheapest:
an [N, N] distance matrix, with masks for "alive", "not itself" and "within
R". Distances are kept squared where only a comparison is needed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def pairwise(pos: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Offsets and squared distances between all drones.

    Args:
      pos: [N, 3] positions.
    Returns:
      diff: [N, N, 3], ``diff[i, j] = p_j - p_i``.
      d2: [N, N] squared distances.
    """
    diff = pos[None, :, :] - pos[:, None, :]
    return diff, jnp.sum(diff * diff, axis=-1)


def others_alive(alive: jax.Array) -> jax.Array:
    """[N, N] mask of pairs (i, j), i != j, both alive."""
    n = alive.shape[0]
    return alive[:, None] & alive[None, :] & ~jnp.eye(n, dtype=bool)


def within(d2: jax.Array, pair_mask: jax.Array, radius) -> jax.Array:
    """[N, N] mask of pairs closer than ``radius`` (strict), among ``pair_mask``."""
    return pair_mask & (d2 < radius * radius)


def nearest(d2: jax.Array, mask: jax.Array, k: int) -> tuple[jax.Array, jax.Array]:
    """The ``k`` nearest masked entries of each row, nearest first.

    Args:
      d2: [N, J] squared distances.
      mask: [N, J] which entries count.
      k: number of slots (static).
    Returns:
      index: [N, k] column indices (arbitrary where not valid).
      valid: [N, k] whether the slot holds a masked entry.
    """
    k_eff = min(k, d2.shape[-1])
    neg = jnp.where(mask, -d2, -jnp.inf)
    top, index = jax.lax.top_k(neg, k_eff)
    valid = jnp.isfinite(top)
    if k_eff < k:  # fewer candidates than slots: pad with invalid slots
        pad = k - k_eff
        index = jnp.pad(index, ((0, 0), (0, pad)))
        valid = jnp.pad(valid, ((0, 0), (0, pad)))
    return index, valid
