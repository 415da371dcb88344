"""The autopilot: collision-free leader paths through a scene, flown with the
leader's own yaw/pitch codes, and the shipped paths it generates
(``jaxflock make-paths``).

A planner finds a corridor monotone in x through a voxel map of the free
space (dynamic programming over x slices, preferring a style's (y, z)
profile and distance from obstacles); a pure-pursuit tracker flies it one
action code per step (:mod:`jaxflock.sim.paths` has the codes and the file
format).
"""

from __future__ import annotations

import dataclasses
import math
import os
from importlib import resources
from typing import Callable

import numpy as np

from .paths import (
    CODE_NONE,
    CODE_PITCH_DOWN,
    CODE_PITCH_UP,
    CODE_TURNS,
    CODE_YAW_LEFT,
    CODE_YAW_RIGHT,
    TWO_PI,
    LeaderPath,
    direction,
)
from .scene import Scene, WorldConfig


@dataclasses.dataclass(frozen=True)
class Style:
    """A preferred (y, z) profile as a function of x: what makes paths differ."""

    name: str
    description: str
    y: Callable[[np.ndarray], np.ndarray]
    z: Callable[[np.ndarray], np.ndarray]


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


STYLES: dict[str, Style] = {
    s.name: s
    for s in (
        Style(
            "weave",
            "weaves left and right at low altitude",
            lambda x: 20.0 * np.sin(2 * np.pi * (x - 30.0) / 260.0),
            lambda x: 13.0 + 0 * x,
        ),
        Style(
            "climb",
            "climbs steadily from low to high altitude",
            lambda x: 6.0 + 0 * x,
            lambda x: 9.0 + 23.0 * _smoothstep((x - 40.0) / 480.0),
        ),
        Style(
            "dive",
            "climbs high early, then dives to low altitude",
            lambda x: -10.0 + 0 * x,
            lambda x: 9.0 + 22.0 * _smoothstep((x - 10.0) / 190.0) - 24.0 * _smoothstep((x - 300.0) / 220.0),
        ),
        Style(
            "corkscrew",
            "spirals around the field's axis",
            lambda x: 16.0 * np.cos(2 * np.pi * (x - 30.0) / 300.0),
            lambda x: 20.0 + 10.0 * np.sin(2 * np.pi * (x - 30.0) / 300.0),
        ),
    )
}


@dataclasses.dataclass(frozen=True)
class AutopilotConfig:
    """Knobs of the autopilot (lengths in world units).

    Attributes:
      x_goal: the path ends once the leader reaches this x.
      clearance: required gap between the leader and every obstacle surface.
      plan_extra: extra gap the planner keeps, so tracking error never eats
        into ``clearance``.
      y_range, z_range: the corridor the leader stays in (inside the field).
      lookahead: pure-pursuit distance along x.
      style_weight, proximity_weight, bend_weight: planner cost weights.
    """

    x_goal: float = 630.0
    clearance: float = 2.0
    plan_extra: float = 2.5
    y_range: tuple[float, float] = (-33.0, 33.0)
    z_range: tuple[float, float] = (5.0, 35.0)
    lookahead: float = 10.0
    style_weight: float = 0.1
    proximity_weight: float = 0.2
    bend_weight: float = 0.3
    max_repairs: int = 12


def autopilot(
    scene: Scene,
    style: str | Style = "weave",
    start=None,
    config: AutopilotConfig | None = None,
    name: str | None = None,
) -> LeaderPath:
    """A collision-free leader path through ``scene``, flown with yaw/pitch codes only.

    The planner finds a corridor monotone in x through a voxel map of the
    free space (dynamic programming over x slices, preferring the style's
    (y, z) profile and distance from obstacles); a pure-pursuit tracker then
    flies it with the leader's own actions. The flown trajectory is checked
    against every obstacle; where it comes too close, those obstacles are
    inflated and the plan is redone.

    Args:
      scene: obstacles to avoid; the leader starts at ``scene.starts[0]``
        unless ``start`` is given.
      style: a key of :data:`STYLES` or a :class:`Style`.
    Raises:
      RuntimeError: if no clear path is found.
    """
    cfg = config or AutopilotConfig()
    if isinstance(style, str):
        if style not in STYLES:
            raise ValueError(f"unknown style {style!r}: use one of {', '.join(STYLES)}")
        style = STYLES[style]
    world = scene.world
    start = np.asarray(scene.starts[0] if start is None else start, dtype=np.float64)
    inflate = np.zeros(scene.n_obstacles)
    for _ in range(cfg.max_repairs + 1):
        plan = _plan_corridor(scene, style, start, cfg, inflate)
        codes, traj = _track(plan, start, world, cfg)
        gaps = _surface_gaps(scene, traj)
        bad = gaps < cfg.clearance
        in_corridor = _in_corridor(traj, cfg)
        if not bad.any() and in_corridor:
            return LeaderPath(
                codes,
                start,
                0.0,
                0.0,
                name=name or style.name,
                description=f"autopilot '{style.name}': {style.description}",
            )
        inflate[bad] += 1.5
        if not in_corridor:
            cfg = dataclasses.replace(
                cfg, y_range=(cfg.y_range[0] + 1, cfg.y_range[1] - 1), z_range=(cfg.z_range[0] + 1, cfg.z_range[1] - 1)
            )
    raise RuntimeError(f"autopilot found no clear path in style {style.name!r} after {cfg.max_repairs} repairs")


def _in_corridor(traj: np.ndarray, cfg: AutopilotConfig) -> bool:
    field = traj[:, 0] >= 30.0
    y, z = traj[field, 1], traj[field, 2]
    return bool(
        np.all(
            (y >= cfg.y_range[0] - 2)
            & (y <= cfg.y_range[1] + 2)
            & (z >= cfg.z_range[0] - 2)
            & (z <= cfg.z_range[1] + 2)
        )
    )


def _surface_gaps(scene: Scene, traj: np.ndarray) -> np.ndarray:
    """Per obstacle, the smallest distance from the trajectory to its surface."""
    from scipy.spatial import cKDTree

    if scene.n_obstacles == 0:
        return np.zeros(0)
    dist, _ = cKDTree(traj).query(scene.centres)
    return dist - scene.radii


def _plan_corridor(scene, style, start, cfg, inflate) -> np.ndarray:
    """A monotone-in-x polyline [X, 3] through free space (DP over x slices)."""
    dx = 2.0  # one y/z cell per two x units caps the climb/turn slope at ~27 degrees
    xs = np.arange(math.floor(start[0]), cfg.x_goal + cfg.lookahead + 20.0, dx)
    ys = np.arange(cfg.y_range[0], cfg.y_range[1] + 0.5, 1.0)
    zs = np.arange(cfg.z_range[0], cfg.z_range[1] + 0.5, 1.0)
    gap = _gap_field(scene, xs, ys, zs, inflate, cap=cfg.clearance + cfg.plan_extra + 6.0)
    need = cfg.clearance + cfg.plan_extra
    yy, zz = np.meshgrid(ys, zs, indexing="ij")
    big = 1e12
    cost = np.full(yy.shape, big)
    iy = int(np.argmin(np.abs(ys - np.clip(start[1], ys[0], ys[-1]))))
    iz = int(np.argmin(np.abs(zs - np.clip(start[2], zs[0], zs[-1]))))
    cost[iy, iz] = 0.0
    moves = [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)]
    back = np.zeros((len(xs),) + yy.shape, dtype=np.int8)
    for i in range(1, len(xs)):
        x = xs[i]
        local = (
            cfg.style_weight * ((yy - style.y(x)) ** 2 + (zz - style.z(x)) ** 2)
            + cfg.proximity_weight * np.maximum(0.0, need + 4.0 - gap[i]) ** 2
        )
        local = np.where(gap[i] < need, big, local)
        cands = np.stack([_shift(cost, a, b, big) + cfg.bend_weight * (abs(a) + abs(b)) for a, b in moves])
        back[i] = np.argmin(cands, axis=0)
        cost = np.minimum(cands.min(axis=0) + local, big)
    if cost.min() >= big:
        raise RuntimeError("no free corridor through the field at this clearance")
    iy, iz = np.unravel_index(int(np.argmin(cost)), cost.shape)
    pts = np.empty((len(xs), 3))
    for i in range(len(xs) - 1, -1, -1):
        pts[i] = xs[i], ys[iy], zs[iz]
        a, b = moves[back[i, iy, iz]]
        iy, iz = iy - a, iz - b
    pts[0, 1:] = start[1:]
    # a light smoothing so the tracker follows curves, not staircase corners
    from scipy.ndimage import gaussian_filter1d

    pts[1:, 1:] = gaussian_filter1d(pts[1:, 1:], sigma=1.5, axis=0, mode="nearest")
    return pts


def _shift(a: np.ndarray, dy: int, dz: int, fill: float) -> np.ndarray:
    """out[y, z] = a[y - dy, z - dz] (arriving at (y, z) by the move (dy, dz))."""
    out = np.full_like(a, fill)
    ny, nz = a.shape
    ys_dst = slice(max(dy, 0), ny + min(dy, 0))
    ys_src = slice(max(-dy, 0), ny + min(-dy, 0))
    zs_dst = slice(max(dz, 0), nz + min(dz, 0))
    zs_src = slice(max(-dz, 0), nz + min(-dz, 0))
    out[ys_dst, zs_dst] = a[ys_src, zs_src]
    return out


def _gap_field(scene, xs, ys, zs, inflate, cap: float) -> np.ndarray:
    """Distance from each voxel to the nearest (inflated) obstacle surface, capped."""
    gap = np.full((len(xs), len(ys), len(zs)), cap)
    if scene.n_obstacles == 0:
        return gap
    dx = xs[1] - xs[0]
    radii = scene.radii + inflate
    for c, r in zip(scene.centres, radii):
        reach = r + cap
        i0, i1 = np.searchsorted(xs, [c[0] - reach, c[0] + reach])
        j0, j1 = np.searchsorted(ys, [c[1] - reach, c[1] + reach])
        k0, k1 = np.searchsorted(zs, [c[2] - reach, c[2] + reach])
        if i0 >= i1 or j0 >= j1 or k0 >= k1:
            continue
        d = (
            np.sqrt(
                (xs[i0:i1, None, None] - c[0]) ** 2
                + (ys[None, j0:j1, None] - c[1]) ** 2
                + (zs[None, None, k0:k1] - c[2]) ** 2
            )
            - r
        )
        # a voxel stands for the stretch of path between slices: be conservative by half a slice
        d = d - 0.5 * dx
        np.minimum(gap[i0:i1, j0:j1, k0:k1], d, out=gap[i0:i1, j0:j1, k0:k1])
    return gap


def _track(plan: np.ndarray, start: np.ndarray, world: WorldConfig, cfg: AutopilotConfig):
    """Fly the plan with pure pursuit, one action code per step."""
    turn, speed = world.turn_rate, world.speed
    yaw = pitch = 0.0
    pos = start.astype(np.float64).copy()
    codes: list[int] = []
    traj = [pos.copy()]
    max_steps = int(4 * (cfg.x_goal - start[0]) / speed) + 1000
    while pos[0] < cfg.x_goal:
        if len(codes) > max_steps:
            raise RuntimeError("autopilot tracker made no progress along x")
        tx = pos[0] + cfg.lookahead
        target = np.array([tx, np.interp(tx, plan[:, 0], plan[:, 1]), np.interp(tx, plan[:, 0], plan[:, 2])])
        delta = target - pos
        want_yaw = math.atan2(delta[1], delta[0])
        want_pitch = math.atan2(delta[2], math.hypot(delta[0], delta[1]))
        e_yaw = (want_yaw - yaw + math.pi) % TWO_PI - math.pi
        e_pitch = (want_pitch - pitch + math.pi) % TWO_PI - math.pi
        code = CODE_NONE
        if max(abs(e_yaw), abs(e_pitch)) > 0.5 * turn:
            if abs(e_yaw) >= abs(e_pitch):
                code = CODE_YAW_LEFT if e_yaw > 0 else CODE_YAW_RIGHT
            else:
                code = CODE_PITCH_UP if e_pitch > 0 else CODE_PITCH_DOWN
        dyaw, dpitch = CODE_TURNS[code]
        if dyaw:
            yaw = (yaw + dyaw * turn) % TWO_PI
        if dpitch:
            pitch = (pitch + dpitch * turn) % TWO_PI
        pos = pos + speed * direction(yaw, pitch)
        codes.append(code)
        traj.append(pos.copy())
    return np.asarray(codes, dtype=np.int8), np.asarray(traj)


#: Shipped path name -> autopilot style.
SHIPPED_STYLES = {"train_1": "weave", "train_2": "climb", "train_3": "dive", "test": "corkscrew"}
#: Every shipped path keeps this gap to the surface of a radius-3.0 sphere
#: at every centre of the 1500-obstacle reference field.
SHIPPED_MARGIN = 2.0


def shipped_clearance_scene() -> Scene:
    """The 1500-obstacle reference field with every radius set to the largest,
    3.0: a path clear of it is clear of every reference field of 0-1500."""
    ref = Scene.reference(1500)
    return dataclasses.replace(
        ref, radii=np.full(ref.n_obstacles, ref.world.obstacle_radius_range[1]), name="reference-1500-max-radius"
    )


def make_shipped_paths(out_dir: str | None = None) -> list[str]:
    """Regenerate ``train_1``..``train_3`` and ``test`` with the autopilot."""
    if out_dir is None:
        out_dir = str(resources.files("jaxflock").joinpath("data", "paths"))
    os.makedirs(out_dir, exist_ok=True)
    scene = shipped_clearance_scene()
    cfg = AutopilotConfig(clearance=SHIPPED_MARGIN)
    files = []
    for name, style in SHIPPED_STYLES.items():
        path = autopilot(scene, style, config=cfg, name=name)
        file = os.path.join(out_dir, f"{name}.json")
        path.save(file)
        files.append(file)
    return files
