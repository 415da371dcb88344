"""Device parameters of scenes and paths: the obstacle grid sized for a
batch, scenes padded to common shapes, neighbour-list sizes for large swarms.

``build_params(scenes, paths)`` turns host-side :class:`~jaxflock.sim.scene.Scene`
and :class:`~jaxflock.sim.paths.LeaderPath` objects into the
:class:`~jaxflock.sim.dynamics.EnvParams` pytree a step reads ([E, ...] for a
batch).
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .. import checks
from ..runtime import quiet_xla_logs
from . import broadphase, neighbours
from .dynamics import EnvParams
from .memory import check_list_fits
from .paths import LeaderPath
from .rules import DEFAULT, KERNEL_AVOIDANCES, Rules, check_rules, sphere_default
from .scene import Scene

#: Default broadphase cell edge (world units); see benchmarks/NOTES.md.
DEFAULT_CELL_SIZE = 7.5


def float_dtype():
    """float64 when ``jax_enable_x64`` is on, else float32."""
    return jnp.zeros(()).dtype if jax.config.jax_enable_x64 else jnp.float32


def _grid_spec(scenes: Sequence[Scene], cell_size: float, rules: Rules = DEFAULT) -> broadphase.GridSpec:
    reach = max(
        max(
            s.world.perception_radius,
            rules.grid_reach(float(s.radii.max()) if s.n_obstacles else 0.0, s.world.drone_radius),
        )
        for s in scenes
    )
    lo = np.min([[b[0] for b in s.world.field_box] for s in scenes], axis=0)
    hi = np.max([[b[1] for b in s.world.field_box] for s in scenes], axis=0)
    for s in scenes:
        if s.n_obstacles:
            lo = np.minimum(lo, s.centres.min(axis=0))
            hi = np.maximum(hi, s.centres.max(axis=0))
    return broadphase.GridSpec.covering(lo, hi, reach, cell_size)


def size_neighbour_list(scenes: Sequence[Scene], paths: Sequence[LeaderPath]) -> neighbours.ListSpec:
    """List sizes that fit the start layouts (measured on the host, with 25% headroom)."""
    from scipy.spatial import cKDTree

    world = scenes[0].world
    spec = neighbours.ListSpec.for_swarm(scenes[0].n_drones, world.perception_radius, world.speed, capacity=8, budget=8)
    most, most_candidates = 1, 1
    for scene, path in zip(scenes, paths):
        pos = scene.starts + (path.start - scene.starts[0])
        counts = np.asarray(cKDTree(pos).query_ball_point(pos, spec.cutoff, return_length=True)) - 1
        cells = np.floor(pos / spec.cutoff).astype(np.int64)
        per_bucket = np.bincount(spec.bucket_of(cells), minlength=int(np.prod(spec.hash_dims)))
        candidates = per_bucket[spec.bucket_of(cells[:, None, :] + neighbours.CELL_OFFSETS[None])].sum(axis=1)
        most = max(most, int(counts.max()))
        most_candidates = max(most_candidates, int(candidates.max()))
    return spec.resized(most, most_candidates)


def build_params(
    scenes: Scene | Sequence[Scene],
    paths: LeaderPath | Sequence[LeaderPath],
    cell_size: float = DEFAULT_CELL_SIZE,
    capacity: int | None = None,
    neighbour_list: bool | None = None,
    step_kernel: bool = False,
    rules: Rules = DEFAULT,
) -> EnvParams:
    """Device parameters for one scene, or stacked [E, ...] for a list.

    Scenes of a batch share one grid geometry and are padded to a common
    obstacle count, grid capacity and path length (padding never enters a
    computation: padded obstacles are listed in no cell, padded codes lie
    past ``path_len``).

    Args:
      neighbour_list: use neighbour lists instead of all pairs; default:
        above :data:`jaxflock.sim.neighbours.LIST_ABOVE` drones.
      step_kernel: step with the CPU step kernel where it applies
        (:mod:`jaxflock.native.kernels`); a recorded setting of the run.
      rules: the rule set (:class:`~jaxflock.sim.rules.Rules`; SPEC 3's by
        default, ``Rules.paper()`` SPEC 7's).
    """
    quiet_xla_logs()  # every environment, trainer and evaluation builds its params here
    single = isinstance(scenes, Scene)
    scene_list = [scenes] if single else list(scenes)
    if not scene_list:
        raise ValueError("no scenes given")
    path_list = [paths] if isinstance(paths, LeaderPath) else list(paths)
    if len(path_list) == 1:
        path_list = path_list * len(scene_list)
    if len(path_list) != len(scene_list):
        raise ValueError(f"{len(path_list)} paths for {len(scene_list)} scenes")
    n_set = {s.n_drones for s in scene_list}
    if len(n_set) != 1:
        raise ValueError(f"all scenes of a batch need the same drone count, got {sorted(n_set)}")
    for p in path_list:
        if len(p) == 0:
            raise ValueError(f"path {p.name!r} has no steps")
    rules = check_rules(rules)
    spec = _grid_spec(scene_list, cell_size, rules)
    unique = {id(s): s for s in scene_list}  # a scene repeated in a batch is gridded once
    grids = {key: broadphase.cell_lists(spec, s.centres)[0] for key, s in unique.items()}
    lists = [grids[id(s)] for s in scene_list]
    k = max(cells.shape[1] for cells in lists)
    if capacity is not None:
        k = max(k, int(capacity))
    m_max = max(s.n_obstacles for s in scene_list)
    t_max = max(len(p) for p in path_list)
    dtype = float_dtype()
    n = scene_list[0].n_drones
    if neighbour_list is None:  # the sequential update sees each drone alone: all pairs at any size
        use_list = n > neighbours.LIST_ABOVE and rules.update != "sequential"
    else:
        use_list = checks.boolean("neighbour_list", neighbour_list)
    list_spec = size_neighbour_list(scene_list, path_list) if use_list else None
    if list_spec is not None:  # before the lists are allocated
        check_list_fits(list_spec, len(scene_list), n)
    if not isinstance(step_kernel, (bool, np.bool_)):
        raise ValueError(f"step_kernel must be True or False, got {step_kernel!r}")
    kernel = bool(step_kernel)
    if rules != DEFAULT:
        _check_rules_apply(rules, kernel, list_spec)
    memo: dict = {}
    items = []
    for s, p, cells in zip(scene_list, path_list, lists):
        key = (id(s), id(p))
        if key not in memo:
            memo[key] = _one_params(s, p, spec, cells, k, m_max, t_max, dtype).replace(
                list_spec=list_spec, step_kernel=kernel, rules=rules
            )
        items.append(memo[key])
    if single:
        return items[0]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *items)


def _check_rules_apply(rules: Rules, kernel: bool, list_spec) -> None:
    # the step kernel: SPEC 3's synchronous step (two avoidance modes), or any sequential update
    if kernel and not (
        (sphere_default(rules) and rules.avoidance in KERNEL_AVOIDANCES) or rules.update == "sequential"
    ):
        raise ValueError(
            f"the step kernels compute SPEC 3's synchronous step with avoidance of {' or '.join(KERNEL_AVOIDANCES)}, "
            f"or a sequential update, not rules {rules.name!r}: leave them off"
        )
    if list_spec is not None and rules.update == "sequential":
        raise ValueError("the sequential update needs all-pairs neighbours, not neighbour lists")


def _one_params(scene, path, spec, lists, k, m_max, t_max, dtype) -> EnvParams:
    m = scene.n_obstacles
    # re-point empty slots at the common padding row, then widen to capacity k
    cells = np.where(lists == m, m_max, lists)
    cells = np.pad(cells, ((0, 0), (0, k - cells.shape[1])), constant_values=m_max)
    centres = np.full((m_max + 1, 3), broadphase.SENTINEL_POSITION)
    centres[:m] = scene.centres
    radii = np.zeros(m_max + 1)
    radii[:m] = scene.radii
    world = scene.world
    yaw, pitch = path.angles(world)
    pos = path.trajectory(world)
    pad_t = t_max - len(path)
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    return EnvParams(
        starts=f(scene.starts + (path.start - scene.starts[0])),
        centres=f(centres),
        radii=f(radii),
        grid=broadphase.to_device(spec, cells, dtype),
        codes=jnp.asarray(np.pad(path.codes.astype(np.int32), (0, pad_t)), jnp.int32),
        path_len=jnp.asarray(len(path), jnp.int32),
        path_pos=f(np.pad(pos, ((0, pad_t), (0, 0)), mode="edge")),
        path_yaw=f(np.pad(yaw, (0, pad_t), mode="edge")),
        path_pitch=f(np.pad(pitch, (0, pad_t), mode="edge")),
        speed=f(world.speed),
        turn_rate=f(world.turn_rate),
        perception_radius=f(world.perception_radius),
        drone_radius=f(world.drone_radius),
        n_obstacles=jnp.asarray(m, jnp.int32),
    )
