"""Static obstacle broadphase: a uniform grid whose cells list every obstacle
that can matter to a drone inside the cell.

Obstacles never move, so the grid is built once per field on the host, and a
drone's obstacle work is a fixed number ``K`` of candidates, whatever the
obstacle count. Every obstacle term of SPEC 3 (avoidance within R, collision
within r_k + r_d, the nearest obstacles within R) only involves obstacles whose
centre lies within ``reach = max(R, r_max + r_d)`` of the drone, so a cell
lists each obstacle whose centre is within ``reach`` (plus a small slack) of
the cell's box. That makes the grid exact: the candidates of a point are a
superset of the obstacles within ``reach`` of it, and the caller applies the
exact distance tests.

Points outside the grid are clamped to the nearest boundary cell. The grid
covers every centre expanded by ``reach``, so such a point has no obstacle
within reach, and the exact tests reject whatever the boundary cell lists.

Capacity ``K`` fits the field by construction: it is the largest cell count
(or a larger capacity asked for, to stack fields); a capacity that is too
small raises :class:`GridCapacityError`, so an obstacle is never dropped.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

#: Far-away position of the padding obstacle that fills empty list slots.
SENTINEL_POSITION = 1.0e6
#: Cells list obstacles within reach + SLACK of their box, so points rounded
#: across a cell boundary in float32 still see every obstacle they must.
SLACK = 1e-2


class GridCapacityError(ValueError):
    """A cell would need more slots than the grid's capacity."""


@dataclasses.dataclass(frozen=True)
class GridSpec:
    """Geometry of a grid: the box it covers and its cell size (host-side)."""

    origin: tuple[float, float, float]
    cell_size: float
    dims: tuple[int, int, int]
    reach: float

    @classmethod
    def covering(cls, lo, hi, reach: float, cell_size: float) -> "GridSpec":
        """A grid over the box [lo, hi] of obstacle centres, expanded by reach."""
        if not (math.isfinite(cell_size) and cell_size > 0):
            raise ValueError(f"cell_size must be a positive number, got {cell_size!r}")
        lo = np.asarray(lo, dtype=np.float64) - reach
        hi = np.asarray(hi, dtype=np.float64) + reach
        dims = tuple(max(1, int(math.ceil((h - low) / cell_size))) for low, h in zip(lo, hi))
        return cls(tuple(float(v) for v in lo), float(cell_size), dims, float(reach))  # type: ignore[arg-type]

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.dims))


@struct.dataclass
class ObstacleGrid:
    """Device-side grid.

    Attributes:
      cells: [C, K] int32 obstacle indices per cell; index M (one past the
        last real obstacle) marks an empty slot.
      origin: [3] lower corner of the grid.
      inv_cell: scalar, 1 / cell size.
      dims: (nx, ny, nz), static.
    """

    cells: jax.Array
    origin: jax.Array
    inv_cell: jax.Array
    dims: tuple[int, int, int] = struct.field(pytree_node=False)

    @property
    def capacity(self) -> int:
        return int(self.cells.shape[-1])


def _box_distance(centres: np.ndarray, cell_ijk: np.ndarray, spec: GridSpec) -> np.ndarray:
    origin = np.asarray(spec.origin)
    lo = origin + cell_ijk * spec.cell_size
    hi = lo + spec.cell_size
    gap = np.maximum(np.maximum(lo - centres, centres - hi), 0.0)
    return np.sqrt(np.sum(gap * gap, axis=-1))


def cell_lists(spec: GridSpec, centres: np.ndarray, capacity: int | None = None) -> tuple[np.ndarray, int]:
    """The [C, K] list of obstacle indices per cell, and the largest cell count.

    Args:
      spec: grid geometry.
      centres: [M, 3] obstacle centres (float64).
      capacity: slots per cell; defaults to the largest count (at least 1).

    Raises:
      GridCapacityError: if ``capacity`` is below the largest cell count.
    """
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    m = centres.shape[0]
    n_cells = spec.n_cells
    dims = np.asarray(spec.dims)
    origin = np.asarray(spec.origin)
    if m:
        margin = spec.reach + SLACK
        first = np.floor((centres - margin - origin) / spec.cell_size).astype(np.int64)
        span = int(math.ceil(2 * margin / spec.cell_size)) + 1
        offs = np.stack(np.meshgrid(*[np.arange(span)] * 3, indexing="ij"), -1).reshape(-1, 3)
        ijk = first[:, None, :] + offs[None, :, :]  # [M, S, 3]
        obstacle = np.broadcast_to(np.arange(m)[:, None], ijk.shape[:2])
        inside = np.all((ijk >= 0) & (ijk < dims), axis=-1)
        near = _box_distance(centres[:, None, :], ijk, spec) <= margin
        keep = inside & near
        ijk, obstacle = ijk[keep], obstacle[keep]
        flat = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        order = np.lexsort((obstacle, flat))
        flat, obstacle = flat[order], obstacle[order]
        counts = np.bincount(flat, minlength=n_cells)
    else:
        flat = obstacle = np.zeros(0, np.int64)
        counts = np.zeros(n_cells, np.int64)
    needed = int(counts.max()) if counts.size else 0
    if capacity is None:
        capacity = max(needed, 1)
    if capacity < needed:
        raise GridCapacityError(
            f"grid capacity {capacity} is below the {needed} obstacles one cell must list; "
            "use a larger capacity or a smaller cell size"
        )
    lists = np.full((n_cells, capacity), m, dtype=np.int32)
    if flat.size:
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(flat.size) - starts[flat]
        lists[flat, slot] = obstacle
    return lists, needed


def to_device(spec: GridSpec, lists: np.ndarray, dtype) -> ObstacleGrid:
    return ObstacleGrid(
        cells=jnp.asarray(lists, dtype=jnp.int32),
        origin=jnp.asarray(spec.origin, dtype=dtype),
        inv_cell=jnp.asarray(1.0 / spec.cell_size, dtype=dtype),
        dims=spec.dims,
    )


def cell_of(grid: ObstacleGrid, points: jax.Array) -> jax.Array:
    """Flat cell index of each point, clamped into the grid.

    Args:
      points: [..., 3] positions.
    Returns:
      [...] int32 cell indices.
    """
    dims = jnp.asarray(grid.dims, dtype=jnp.int32)
    ijk = jnp.floor((points - grid.origin) * grid.inv_cell)
    # Clip in float first: a far-away point must not overflow the int cast.
    ijk = jnp.clip(ijk, 0, dims - 1).astype(jnp.int32)
    return (ijk[..., 0] * grid.dims[1] + ijk[..., 1]) * grid.dims[2] + ijk[..., 2]


def candidates(grid: ObstacleGrid, points: jax.Array) -> jax.Array:
    """Candidate obstacle indices for each point.

    Args:
      points: [..., 3] positions.
    Returns:
      [..., K] int32 indices into the padded obstacle arrays (M = empty).
    """
    return grid.cells[cell_of(grid, points)]
