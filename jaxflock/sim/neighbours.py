"""Drone-drone neighbour geometry of one swarm.

Two representations of "the other drones a drone looks at":

- **dense** (small swarms, the paper's 30): all pairs, [N, N] arrays; the
  partner of column j is drone j.
- **list** (large swarms): a Verlet neighbour list, [N, K] partner indices
  of the drones within ``R + skin`` when the list was built, rebuilt every
  ``rebuild_every`` steps. Every drone flies exactly ``speed`` per step, so
  two drones close in by at most ``2 * speed`` per step: with
  ``skin >= 2 * speed * rebuild_every`` no pair that comes within R (or
  within a collision distance) is missed between rebuilds. The list is built
  from a hashed cell list (cells of edge ``R + skin``, 27 around each drone),
  like jax-md's ``partition``.

Capacities are fixed at build time (shapes stay static under jit); a list or
cell with more entries than its capacity sets an ``overflow`` flag that is
carried in the state, checked outside jit and never ignored (see
:meth:`jaxflock.task.env.FlockEnv.rollout`, which resizes and reruns).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

#: Above this many drones the environment uses neighbour lists (measured, see benchmarks/NOTES.md).
LIST_ABOVE = 150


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


def alive_members(alive: jax.Array) -> jax.Array:
    """[N] mask of the members (drones 1..N-1, not the leader) that are alive."""
    return alive & (jnp.arange(alive.shape[-1]) > 0)


def others_alive(alive: jax.Array) -> jax.Array:
    """[N, N] mask of pairs (i, j), i != j, both alive."""
    n = alive.shape[0]
    return alive[:, None] & alive[None, :] & ~jnp.eye(n, dtype=bool)


def within(d2: jax.Array, pair_mask: jax.Array, radius) -> jax.Array:
    """Mask of pairs closer than ``radius`` (strict), among ``pair_mask``."""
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


# ============================================================ neighbour lists
@dataclasses.dataclass(frozen=True)
class ListSpec:
    """Static sizes of the neighbour list (part of the compiled program).

    Attributes:
      capacity: partner slots per drone.
      budget: candidate slots per drone while building: the drones of the
        27 hash cells around it, walked cell by cell.
      hash_dims: (hx, hy, hz) of the cell hash table, each >= 3 so that the
        27 cells around a drone fall in 27 different buckets.
      cutoff: R + skin, the list's radius and the cell edge.
      rebuild_every: steps between rebuilds.
    """

    capacity: int
    budget: int
    hash_dims: tuple[int, int, int]
    cutoff: float
    rebuild_every: int

    @classmethod
    def for_swarm(
        cls, n_drones: int, radius: float, speed: float, capacity: int = 64, budget: int = 256, rebuild_every: int = 5
    ) -> "ListSpec":
        skin = 2.0 * speed * rebuild_every
        side = max(3, int(math.ceil((2.0 * n_drones) ** (1.0 / 3.0))))
        return cls(int(capacity), int(budget), (side, side, side), float(radius + skin), int(rebuild_every))

    def resized(self, needed: int, budget_needed: int) -> "ListSpec":
        """Sizes with 25% headroom over what was needed (multiples of 8)."""
        grow = lambda have, need: have if need <= have else int(math.ceil(need * 1.25 / 8.0)) * 8  # noqa: E731
        return dataclasses.replace(self, capacity=grow(self.capacity, needed), budget=grow(self.budget, budget_needed))

    def bucket_of(self, cell):
        """Hash bucket of integer cell coordinates [..., 3] (numpy or jax)."""
        hx, hy, hz = self.hash_dims
        return (cell[..., 0] % hx * hy + cell[..., 1] % hy) * hz + cell[..., 2] % hz


@struct.dataclass
class NeighbourList:
    """Partners of every drone, as built at step ``built_at``.

    Attributes:
      partner: [N, K] int32 drone indices; N marks an empty slot.
      built_at: int32, the step counter when built.
      max_count: int32, the most partners any drone had (for resizing).
      max_candidates: int32, the most drones in any drone's 27 cells.
      overflow: bool, a drone had more partners or candidates than the
        capacities since the state was made (sticky).
    """

    partner: jax.Array
    built_at: jax.Array
    max_count: jax.Array
    max_candidates: jax.Array
    overflow: jax.Array


#: The 27 cells around a cell (itself included), [27, 3]. Numpy, so importing
#: jaxflock starts no XLA backend; the broadphase and list sizing share it.
CELL_OFFSETS = np.array([[a, b, c] for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)], dtype=np.int32)


def build_list(pos: jax.Array, alive: jax.Array, spec: ListSpec, t) -> NeighbourList:
    """A neighbour list of the alive drones within ``spec.cutoff`` (exact).

    Drones are sorted by hash bucket; each drone walks the occupied slots of
    its 27 cells (``budget`` slots), keeps those within the cutoff, and the
    first ``capacity`` of them become its partners (found by binary search
    on the running count: gathers, not scatters, which are slow on CPU).

    Args:
      pos: [N, 3] positions; alive: [N] bool; t: the step counter.
    """
    n = pos.shape[0]
    n_buckets = spec.hash_dims[0] * spec.hash_dims[1] * spec.hash_dims[2]
    cell = jnp.floor(pos / spec.cutoff).astype(jnp.int32)
    bucket = jnp.where(alive, spec.bucket_of(cell), n_buckets)  # dead drones in no bucket
    order = jnp.argsort(bucket)
    start = jnp.searchsorted(bucket[order], jnp.arange(n_buckets + 1), side="left")
    counts = start[1:] - start[:-1]
    around = spec.bucket_of(cell[:, None, :] + CELL_OFFSETS[None])  # [N, 27], all different
    cell_count, cell_start = counts[around], start[around]
    cum = jnp.cumsum(cell_count, axis=1)  # drones in the first c+1 cells
    total = cum[:, -1]
    slot = jnp.arange(spec.budget, dtype=jnp.int32)
    which = jnp.sum(cum[:, None, :] <= slot[None, :, None], axis=2)  # the cell each slot falls in
    before = jnp.where(which > 0, jnp.take_along_axis(cum, jnp.clip(which - 1, 0, 26), 1), 0)
    source = jnp.take_along_axis(cell_start, jnp.clip(which, 0, 26), 1) + slot[None, :] - before
    cand = order[jnp.clip(source, 0, n - 1)]
    offset = pos[cand] - pos[:, None, :]
    d2 = jnp.sum(offset * offset, axis=-1)
    close = (
        (slot[None, :] < total[:, None])
        & (cand != jnp.arange(n)[:, None])
        & (d2 < spec.cutoff * spec.cutoff)
        & alive[:, None]
    )
    running = jnp.cumsum(close, axis=1, dtype=jnp.int32)
    kth = jax.vmap(lambda row: jnp.searchsorted(row, jnp.arange(1, spec.capacity + 1, dtype=jnp.int32)))(running)
    partner = jnp.where(kth < spec.budget, jnp.take_along_axis(cand, jnp.clip(kth, 0, spec.budget - 1), 1), n)
    max_count = jnp.max(running[:, -1]).astype(jnp.int32)
    max_candidates = jnp.max(jnp.where(alive, total, 0)).astype(jnp.int32)
    overflow = (max_count > spec.capacity) | (max_candidates > spec.budget)
    return NeighbourList(
        partner=partner.astype(jnp.int32),
        built_at=jnp.asarray(t, jnp.int32),
        max_count=max_count,
        max_candidates=max_candidates,
        overflow=overflow,
    )


def refresh_list(nl: NeighbourList, pos: jax.Array, alive: jax.Array, spec: ListSpec, t) -> NeighbourList:
    """Rebuild when ``rebuild_every`` steps have passed since the last build."""
    due = (jnp.asarray(t, jnp.int32) - nl.built_at) >= spec.rebuild_every
    new = jax.lax.cond(due, lambda: build_list(pos, alive, spec, t), lambda: nl)
    return new.replace(
        overflow=new.overflow | nl.overflow,
        max_count=jnp.maximum(new.max_count, nl.max_count),
        max_candidates=jnp.maximum(new.max_candidates, nl.max_candidates),
    )


def list_pairs(pos: jax.Array, nl: NeighbourList) -> tuple[jax.Array, jax.Array]:
    """Offsets [N, K, 3] (``p_partner - p_i``) and squared distances [N, K]."""
    n = pos.shape[0]
    other = pos[jnp.clip(nl.partner, 0, n - 1)]
    diff = other - pos[:, None, :]
    return diff, jnp.sum(diff * diff, axis=-1)


def list_pair_mask(partner: jax.Array, alive: jax.Array) -> jax.Array:
    """[N, K] mask of real slots whose two drones are alive."""
    n = alive.shape[0]
    return (partner < n) & alive[:, None] & alive[jnp.clip(partner, 0, n - 1)]
