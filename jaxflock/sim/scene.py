"""Scenes: the world's constants, where the drones start, where the obstacles are.

A :class:`Scene` is host-side data (numpy, float64) that both simulators are
built from: the JAX environment turns it into device arrays, the PyBullet
reference environment into bodies. It never changes during an episode.

Units: lengths in world units (the paper's PyBullet units), angles in
radians, time in steps.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np

from .. import checks
from .memory import check_scene_fits

Box = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]

#: Obstacle counts the paper used (SPEC 1); any count >= 0 works.
PAPER_OBSTACLE_COUNTS = (0, 250, 500, 750, 1000, 1250, 1500)

#: Key streams of the evaluation suites (SPEC 6.1): random scene k of a suite
#: is drawn from ``PRNGKey(base + k)``; see :mod:`jaxflock.results.evaluation`.
SUITE_KEY_BASE = {"test": 10_000, "validation": 20_000}
#: Training seeds stay below every suite key, so no training run draws a suite scene.
MAX_TRAINING_SEED = min(SUITE_KEY_BASE.values()) - 1


def check_count(name: str, value, minimum: int = 0) -> int:
    """Return ``value`` as an int in ``[minimum, 2**31 - 1]`` (an integral
    float such as ``750.0`` counts), or raise a ValueError that names it."""
    if isinstance(value, numbers.Real) and not isinstance(value, (bool, numbers.Integral)):
        if math.isfinite(float(value)) and float(value).is_integer() and abs(float(value)) <= 2**53:
            value = int(value)
    return checks.integer(name, value, minimum)


def check_positive(name: str, value) -> float:
    """Return ``value`` as a finite float > 0, or raise a ValueError naming it."""
    if isinstance(value, str):  # the API takes numbers; text is the CLI's to parse
        try:
            value = float(value)
        except ValueError:
            raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    return checks.positive(name, value)


#: The range a world length may take (world units): the field is about 1,200
#: long, and float32 positions there resolve about 1e-4; outside it a step is
#: lost in rounding (or flies off the world), so such lengths are refused.
MIN_LENGTH, MAX_LENGTH = 1e-6, 1e4


def check_length(name: str, value) -> float:
    """A world length (speed per step, radius) in [MIN_LENGTH, MAX_LENGTH]."""
    check_positive(name, value)
    return checks.number(name, float(value), MIN_LENGTH, MAX_LENGTH)


def _check_box(name: str, box) -> Box:
    try:
        out = tuple((float(lo), float(hi)) for lo, hi in box)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be three (low, high) pairs, got {box!r}") from None
    if not all(abs(v) <= 1e6 for pair in out for v in pair):  # also refuses NaN and infinity
        raise ValueError(f"{name} must hold finite numbers within +-1e6, got {box!r}")
    if len(out) != 3 or any(not (lo <= hi) for lo, hi in out):
        raise ValueError(f"{name} must be three (low, high) pairs with low <= high, got {box!r}")
    return out  # type: ignore[return-value]


@dataclasses.dataclass(frozen=True)
class WorldConfig:
    """The world's constants (SPEC 1). Frozen: build a new one to change it.

    Attributes:
      speed: distance every drone flies per step (units/step), leader included.
      turn_rate: the leader's yaw/pitch change per action (rad/step).
      perception_radius: R, one radius for all five principles (strict ``<``).
      drone_radius: r_d, drones are spheres of this radius for collisions.
      start_box: ((x0,x1),(y0,y1),(z0,z1)) the drones start in (uniform).
      field_box: the box obstacle centres are drawn from.
      obstacle_radius_range: (low, high) of the uniform obstacle radii.
    """

    speed: float = 0.1
    turn_rate: float = 0.01
    perception_radius: float = 5.0
    drone_radius: float = 0.1
    start_box: Box = ((-10.0, 10.0), (-10.0, 10.0), (5.0, 10.0))
    field_box: Box = ((30.0, 1210.0), (-40.0, 40.0), (0.0, 40.0))
    obstacle_radius_range: tuple[float, float] = (0.5, 3.0)

    def __post_init__(self):
        for name in ("speed", "perception_radius", "drone_radius"):
            object.__setattr__(self, name, check_length(name, getattr(self, name)))
        object.__setattr__(self, "turn_rate", checks.number("turn_rate", self.turn_rate, above=0.0, maximum=math.pi))
        object.__setattr__(self, "start_box", _check_box("start_box", self.start_box))
        object.__setattr__(self, "field_box", _check_box("field_box", self.field_box))
        lo, hi = (float(v) for v in self.obstacle_radius_range)
        if not (0.0 < lo <= hi) or not math.isfinite(hi):
            raise ValueError(f"obstacle_radius_range must satisfy 0 < low <= high, got {self.obstacle_radius_range!r}")
        object.__setattr__(self, "obstacle_radius_range", (lo, hi))


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """Start positions and sphere obstacles of one world (host-side, float64).

    Attributes:
      starts: [N, 3] start positions; row 0 is the leader.
      centres: [M, 3] obstacle centres.
      radii: [M] obstacle radii.
      world: the constants both simulators use.
      name: a label for reports ("reference-750", "random", ...).
    """

    starts: np.ndarray
    centres: np.ndarray
    radii: np.ndarray
    world: WorldConfig = WorldConfig()
    name: str = "custom"

    def __post_init__(self):
        starts = np.asarray(self.starts, dtype=np.float64)
        centres = np.asarray(self.centres, dtype=np.float64).reshape(-1, 3)
        radii = np.asarray(self.radii, dtype=np.float64).reshape(-1)
        if starts.ndim != 2 or starts.shape[1] != 3:
            raise ValueError(f"starts must have shape [N, 3], got {starts.shape}")
        if starts.shape[0] < 2:
            raise ValueError(f"a swarm needs at least 2 drones (a leader and a member), got {starts.shape[0]}")
        if centres.shape[0] != radii.shape[0]:
            raise ValueError(f"{centres.shape[0]} obstacle centres but {radii.shape[0]} radii")
        for name, arr in (("starts", starts), ("centres", centres), ("radii", radii)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contains a non-finite value")
        if radii.size and radii.min() <= 0.0:
            raise ValueError(f"obstacle radii must be positive, got {radii.min()!r}")
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "centres", centres)
        object.__setattr__(self, "radii", radii)

    @property
    def n_drones(self) -> int:
        return int(self.starts.shape[0])

    @property
    def n_obstacles(self) -> int:
        return int(self.centres.shape[0])

    def __repr__(self) -> str:
        return f"Scene({self.name!r}, drones={self.n_drones}, obstacles={self.n_obstacles})"

    # ----------------------------------------------------------- constructors
    @classmethod
    def reference(cls, obstacles: int = 750, n_drones: int = 30, world: WorldConfig | None = None) -> "Scene":
        """The paper's layout (SPEC 1), bit-compatible with its scenes.

        numpy's legacy global generator is seeded with 42 and then restored,
        so calling this never disturbs a caller's ``np.random`` stream.
        """
        obstacles = check_count("obstacles", obstacles)
        n_drones = check_count("n_drones", n_drones, minimum=2)
        check_scene_fits(obstacles)
        world = world or WorldConfig()
        saved = np.random.get_state()
        try:
            starts = _reference_starts(n_drones, world.start_box)
            centres, radii = _reference_obstacles(obstacles)
        finally:
            np.random.set_state(saved)
        return cls(starts, centres, radii, world, name=f"reference-{obstacles}")

    @classmethod
    def large_swarm(cls, n_drones: int, obstacles: int = 750, world: WorldConfig | None = None) -> "Scene":
        """The reference layout for any swarm size, with the start box widened
        in x and y so the drones start as densely packed as the paper's 30
        (one drone per 66.7 cubic units)."""
        world = world or WorldConfig()
        scale = math.sqrt(n_drones / 30.0)
        (x0, x1), (y0, y1), z = world.start_box
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        box = ((cx + (x0 - cx) * scale, cx + (x1 - cx) * scale), (cy + (y0 - cy) * scale, cy + (y1 - cy) * scale), z)
        scene = cls.reference(obstacles, n_drones=n_drones, world=dataclasses.replace(world, start_box=box))
        return dataclasses.replace(scene, name=f"large-{n_drones}-{obstacles}")

    @classmethod
    def random(
        cls,
        key,
        obstacles: int = 750,
        n_drones: int = 30,
        world: WorldConfig | None = None,
        clear_path: np.ndarray | None = None,
        clearance: float = 2.0,
    ) -> "Scene":
        """A random layout drawn from a JAX PRNG key (uniform, as in SPEC 1).

        Args:
          key: a ``jax.random`` key; the same key gives the same scene.
          obstacles: obstacle count drawn before clearing.
          clear_path: optional [T, 3] leader trajectory; obstacles whose
            surface comes within ``clearance`` of it are dropped, so the
            leader's path is never blocked. The kept count is ``n_obstacles``.
        """
        import jax  # local: scene building is host-side and must stay cheap to import

        obstacles = check_count("obstacles", obstacles)
        n_drones = check_count("n_drones", n_drones, minimum=2)
        check_scene_fits(obstacles)
        world = world or WorldConfig()
        k_start, k_centre, k_radius = jax.random.split(key, 3)
        starts = _uniform_in_box(jax, k_start, n_drones, world.start_box)
        centres = _uniform_in_box(jax, k_centre, obstacles, world.field_box)
        lo, hi = world.obstacle_radius_range
        # float32 draws whatever jax_enable_x64 says: a key names one scene in both precisions
        radii = np.asarray(
            jax.random.uniform(k_radius, (obstacles,), jax.numpy.float32, minval=lo, maxval=hi), dtype=np.float64
        )
        scene = cls(starts, centres, radii, world, name="random")
        if clear_path is not None:
            scene = scene.cleared_around(clear_path, clearance)
        return scene

    # ------------------------------------------------------------ transforms
    def cleared_around(self, trajectory: np.ndarray, clearance: float = 2.0) -> "Scene":
        """Drop obstacles whose surface lies within ``clearance`` of a trajectory.

        Args:
          trajectory: [T, 3] points (e.g. the leader's positions, one per step).
        """
        from scipy.spatial import cKDTree

        clearance = float(clearance)
        if not math.isfinite(clearance) or clearance < 0:
            raise ValueError(f"clearance must be >= 0, got {clearance!r}")
        traj = np.asarray(trajectory, dtype=np.float64).reshape(-1, 3)
        if self.n_obstacles == 0 or traj.shape[0] == 0:
            return self
        # The trajectory is sampled every step (0.1 units), so the distance to
        # the nearest sample overestimates the distance to the polyline by at
        # most half a step; that slack is added to the clearance.
        seg = np.linalg.norm(np.diff(traj, axis=0), axis=1)
        slack = 0.5 * float(seg.max()) if seg.size else 0.0
        dist, _ = cKDTree(traj).query(self.centres)
        keep = dist - self.radii >= clearance + slack
        return dataclasses.replace(self, centres=self.centres[keep], radii=self.radii[keep])


def _reference_starts(n_drones: int, box: Box) -> np.ndarray:
    np.random.seed(42)
    out = np.empty((n_drones, 3))
    for i in range(n_drones):  # x, y, z in that order for each drone, as the paper drew them
        for k in range(3):
            out[i, k] = np.random.uniform(*box[k])
    return out


def _reference_obstacles(n: int) -> tuple[np.ndarray, np.ndarray]:
    np.random.seed(42)
    centres = np.empty((n, 3))
    for k in range(n):
        centres[k, 0] = 10 + np.random.uniform(20, 1200)
        centres[k, 1] = np.random.uniform(-40, 40)
        centres[k, 2] = np.random.uniform(0, 40)
    radii = np.random.uniform(0.5, 3.0, n)
    return centres, np.asarray(radii, dtype=np.float64).reshape(n)


def _uniform_in_box(jax, key, n: int, box: Box) -> np.ndarray:
    lo = np.array([b[0] for b in box])
    hi = np.array([b[1] for b in box])
    u = np.asarray(jax.random.uniform(key, (n, 3), jax.numpy.float32), dtype=np.float64)
    return lo + u * (hi - lo)
