"""The parity harness: replay one policy in both simulators and compare.

Both start from the same state (the JAX reset state, copied into PyBullet's
bodies) and run the same policy object. The report holds each engine's
paper numbers, the removal events of each (step, drone, kind), and the
position error per step (largest distance between the two engines' copies of
a drone alive in both).

Precision: PyBullet runs in float64. Run JAX in float64 too
(``jax.config.update("jax_enable_x64", True)`` before anything else) to
compare the dynamics themselves: the engines then agree to about 1e-12. In
float32 the swarm's own sensitivity amplifies rounding (errors grow about
e-fold every 20 steps for the boids options on the test scene), so float32
trajectories agree to 1e-3 only for the first couple of hundred steps; see
``docs/parity.md``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from ..sim.rules import DEFAULT, Rules
from ..task.env import FlockEnv
from .bullet_env import BulletFlockEnv
from .engines import EngineRun, Event, ParityReport, _window_events, run_bullet, run_jax  # noqa: F401 (re-exported)


def _checked(steps, tolerance, key, default_tolerance: float):
    """The harness's own arguments, checked where they enter: ``steps`` None or
    an integer >= 1, ``tolerance`` a number >= 0 (None: ``default_tolerance``),
    ``key`` None or one PRNG key."""
    import jax

    from .. import checks

    if steps is not None:
        steps = checks.integer("steps", steps, 1)
    tolerance = default_tolerance if tolerance is None else checks.number("tolerance", tolerance, 0.0)
    if key is None:
        return steps, tolerance, jax.random.PRNGKey(0)
    shape, dtype = getattr(key, "shape", None), getattr(key, "dtype", None)
    typed = dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key) and shape == ()
    if not typed and not (shape == (2,) and dtype == np.uint32):
        raise ValueError(f"key must be one PRNG key (jax.random.PRNGKey or jax.random.key), got {key!r}"[:200])
    return steps, tolerance, key


def _precision_tolerance() -> float:
    import jax

    # SPEC 6.2's 1e-6 is for float64; float32 rounding alone parts two correct engines by more
    return 1e-6 if jax.config.jax_enable_x64 else 1e-3


def check_bullet_rules(bullet, rules) -> None:
    """A reference environment handed in must follow the rules the JAX side runs."""
    if bullet is not None and bullet.rules != rules:
        raise ValueError(f"the PyBullet environment follows rules {bullet.rules.name!r}, not {rules.name!r}")


def replay(
    scene,
    path,
    policy,
    steps: int | None = None,
    key=None,
    tolerance: float | None = 1e-3,
    bullet: BulletFlockEnv | None = None,
    progress=None,
    on_step=None,
    step_kernel: bool = False,
    rules: Rules = DEFAULT,
) -> ParityReport:
    """Run ``policy`` in both engines from the same start and compare.

    Args:
      scene, path: what both engines are built from.
      policy: a policy object (``BoidsPolicy``, a trained policy).
      steps: stop early (default: the whole episode).
      tolerance: largest position error still counted as agreement.
      bullet: an existing reference environment to reuse (it is reset).
      progress: ``progress(done, total, seconds)`` after each PyBullet step.
      on_step: ``on_step(t)`` after each PyBullet step (camera, video frames).
      step_kernel: the JAX side with the CPU step kernel.
      rules: the rule set both engines follow (:class:`~jaxflock.sim.rules.Rules`).
    """
    import jax

    steps, tolerance, key = _checked(steps, tolerance, key, 1e-3)
    env = FlockEnv(scene, path, step_kernel=step_kernel, rules=rules)
    start = env.reset()
    jax_run = run_jax(env, policy, steps, key)
    check_bullet_rules(bullet, rules)
    own = bullet is None
    bullet = bullet or BulletFlockEnv(scene, path, visuals=False, rules=rules)
    try:
        bullet.set_state(
            np.asarray(start.pos, np.float64),
            np.asarray(start.dir, np.float64),
            np.asarray(start.alive),
            float(start.yaw),
            float(start.pitch),
            int(start.t),
        )
        budget = steps if steps is not None else len(env.paths[0]) - int(start.t)
        bullet_run = run_bullet(bullet, policy, budget, key, progress, on_step)
    finally:
        if own:
            bullet.close()
    precision = "float64" if jax.config.jax_enable_x64 else "float32"
    return ParityReport(jax_run, bullet_run, tolerance, precision)


# ============================================== re-synchronised windows (SPEC 6.2)
@dataclasses.dataclass
class WindowReport:
    """Whole-episode parity by re-synchronised windows.

    Every ``window`` steps PyBullet is set to the JAX snapshot (positions,
    directions, alive, leader yaw/pitch and path index) and both engines run
    the next window; ``rows`` has one dict per window with its events and
    largest position error. ``jax`` is the JAX engine's whole episode.
    """

    rows: list[dict]
    window: int
    tolerance: float
    precision: str
    jax: EngineRun

    @property
    def windows(self) -> int:
        return len(self.rows)

    @property
    def windows_agree(self) -> int:
        return sum(r["agree"] for r in self.rows)

    @property
    def max_window_position_error(self) -> float:
        return max((r["max_position_error"] for r in self.rows), default=0.0)

    @property
    def agree(self) -> bool:
        return self.windows_agree == self.windows

    def position_error(self) -> np.ndarray:
        """[S] largest position difference per step, windows concatenated."""
        return np.concatenate([r["_error"] for r in self.rows]) if self.rows else np.zeros(0)

    def to_json(self) -> dict:
        return {
            "mode": "resync",
            "window": self.window,
            "precision": self.precision,
            "tolerance": self.tolerance,
            "steps": int(sum(r["steps"] for r in self.rows)),
            "windows": self.windows,
            "windows_agree": self.windows_agree,
            "max_window_position_error": self.max_window_position_error,
            "events": int(sum(len(r["events_jax"]) for r in self.rows)),
            "agree": self.agree,
            "first_disagreeing_window": next((r["window"] for r in self.rows if not r["agree"]), None),
            "alive_end_jax": self.jax.summary()["alive_end"],
            "jax": self.jax.summary(),
            "per_window": [{k: v for k, v in r.items() if not k.startswith("_")} for r in self.rows],
        }


def replay_windows(
    scene,
    path,
    policy,
    window: int = 100,
    steps: int | None = None,
    key=None,
    tolerance: float | None = None,
    bullet: BulletFlockEnv | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    on_step: Callable[[int], None] | None = None,
    step_kernel: bool = False,
    rules: Rules = DEFAULT,
) -> WindowReport:
    """Run ``policy`` through a whole episode in JAX; every ``window`` steps
    restart PyBullet from the JAX snapshot and compare the next window.

    A window agrees when both engines remove the same drones at the same steps
    with the same kinds, run the same number of steps, and every drone alive
    in both stays within ``tolerance`` (default: SPEC 6.2's 1e-6 in float64,
    1e-3 in float32, the precision JAX runs in).

    A window that parts on positions alone (same events, same steps) is also
    given its **conditioning control**: JAX run again through it from its
    snapshot with every alive drone's coordinates moved by one ulp. Its
    ``control_error`` is how far rounding alone parts the dynamics there; a
    PyBullet error at or below it is the flock's sensitivity (a pair flying
    close amplifies rounding e-fold in a few steps), not a difference of the
    engines. The window still counts as disagreeing: ``--resync`` with a
    shorter window tells.
    """
    import jax

    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"window must be a positive integer, got {window!r}")
    steps, tolerance, key = _checked(steps, tolerance, key, _precision_tolerance())
    env = FlockEnv(scene, path, step_kernel=step_kernel, rules=rules)
    state = env.reset()
    total = len(env.paths[0]) - int(state.t)
    if steps is not None:
        total = min(total, int(steps))
    # a window longer than what is flown would only size the recorded chunk (memory) for nothing
    window = max(1, min(window, total))
    chunk = env.compile_chunk(policy, window, state, key, record=True)
    check_bullet_rules(bullet, rules)
    own = bullet is None
    bullet = bullet or BulletFlockEnv(scene, path, visuals=False, rules=rules)
    rows, jax_pos, jax_alive, seconds = [], [], [], []
    done_steps, t_start = 0, time.perf_counter()
    try:
        while done_steps < total and not bool(state.done):
            n = min(window, total - done_steps)
            t0 = int(state.t)
            snapshot, snapshot_key = state, key
            bullet.set_state(
                np.asarray(state.pos, np.float64),
                np.asarray(state.dir, np.float64),
                np.asarray(state.alive),
                float(state.yaw),
                float(state.pitch),
                t0,
            )
            c0 = time.perf_counter()
            state, key, (metrics, (pos, alive)) = chunk(state, key, n)
            jax.block_until_ready(state)
            seconds.append((time.perf_counter() - c0) / n)
            active = np.asarray(metrics.active, bool)[:n]
            j_pos = np.asarray(pos, np.float64)[:n][active]
            j_alive = np.asarray(alive, bool)[:n][active]
            b_pos, b_alive = [], []
            for k in range(n):
                if bullet.done:
                    break
                bullet.step(policy, key)
                p, _ = bullet.poses()
                b_pos.append(p)
                b_alive.append(bullet.alive)
                if on_step is not None:
                    on_step(done_steps + k)
            s = min(len(j_pos), len(b_pos))
            if s:
                both = j_alive[:s] & np.asarray(b_alive[:s])
                err = np.linalg.norm(j_pos[:s] - np.asarray(b_pos[:s]), axis=-1)
                error = np.where(both.any(axis=1), np.max(np.where(both, err, 0.0), axis=1), 0.0)
            else:
                error = np.zeros(0)
            stop = t0 + n
            ev_j = _window_events(np.asarray(state.removed_at), np.asarray(state.removal_kind), t0, stop)
            ev_b = _window_events(bullet.removed_at, bullet.removal_kind, t0, stop)
            max_err = float(error.max()) if error.size else 0.0
            control = None
            if ev_j == ev_b and len(j_pos) == len(b_pos) and max_err > tolerance:
                control = _control_error(chunk, snapshot, snapshot_key, n, j_pos, j_alive, active)
            rows.append(
                {
                    "window": len(rows),
                    "start": t0,
                    "steps": int(len(j_pos)),
                    "steps_pybullet": int(len(b_pos)),
                    "events_jax": [list(e) for e in ev_j],
                    "events_pybullet": [list(e) for e in ev_b],
                    "events_agree": ev_j == ev_b,
                    "max_position_error": max_err,
                    "agree": ev_j == ev_b and len(j_pos) == len(b_pos) and max_err <= tolerance,
                    "control_error": control,
                    "_error": error,
                }
            )
            jax_pos.append(j_pos)
            jax_alive.append(j_alive)
            done_steps += n
            if progress is not None:
                progress(done_steps, total, time.perf_counter() - t_start)
    finally:
        if own:
            bullet.close()
    n_drones = env.n_drones
    s_total = int(sum(len(p) for p in jax_pos))
    jax_run = EngineRun(
        pos=np.concatenate(jax_pos) if jax_pos else np.zeros((0, n_drones, 3)),
        alive=np.concatenate(jax_alive) if jax_alive else np.zeros((0, n_drones), bool),
        removed_at=np.asarray(state.removed_at),
        removal_kind=np.asarray(state.removal_kind),
        step_seconds=np.repeat(seconds, [len(p) for p in jax_pos])[:s_total] if seconds else np.zeros(0),
        n_drones=n_drones,
    )
    precision = "float64" if jax.config.jax_enable_x64 else "float32"
    return WindowReport(rows, window, tolerance, precision, jax_run)


def _control_error(chunk, state, key, n, j_pos, j_alive, active) -> float:
    """Largest distance between the window's JAX run and JAX from the same
    snapshot with every alive drone's coordinates moved one ulp: [S, N, 3]."""
    import jax.numpy as jnp

    pos = np.asarray(state.pos)
    # each coordinate one ulp up or down (fixed draws): a shift of all alike would move the flock as a whole
    toward = np.where(np.random.default_rng(0).random(pos.shape) < 0.5, -np.inf, np.inf)
    moved = np.where(np.asarray(state.alive)[:, None], np.nextafter(pos, toward), pos)
    _, _, (_, (c_pos, c_alive)) = chunk(state.replace(pos=jnp.asarray(moved, state.pos.dtype)), key, n)
    c_pos = np.asarray(c_pos, np.float64)[:n][active]
    both = j_alive & np.asarray(c_alive, bool)[:n][active]
    err = np.linalg.norm(j_pos - c_pos, axis=-1)
    return float(np.max(np.where(both, err, 0.0))) if err.size else 0.0


# ==================================================== statistical check (SPEC 6.2)
@dataclasses.dataclass
class StatisticalReport:
    """JAX against PyBullet over the random scenes of a suite: per-scene
    survivors and mean leader distance, and their paired differences."""

    suite: dict
    per_scene: list[dict]
    paired: dict
    precision: str

    @property
    def agree(self) -> bool:
        return all(p["verdict"] == "contains 0" for p in self.paired.values())

    def values(self, metric: str, engine: str) -> list:
        """``metric`` (``alive_end``, ``mean_leader_distance``, ``steps``) of
        every scene in one engine (``jax`` or ``pybullet``), None where a
        scene has no value."""
        return [r[f"{metric}_{engine}"] for r in self.per_scene]

    def mean(self, metric: str, engine: str) -> float:
        """Mean of ``metric`` over the scenes with a value, in one engine."""
        return float(np.mean([v for v in self.values(metric, engine) if v is not None]))

    def to_json(self) -> dict:
        return {
            "mode": "statistical",
            "suite": self.suite,
            "scenes": len(self.per_scene),
            "precision_jax": self.precision,
            "paired_jax_minus_pybullet": self.paired,
            "agree": self.agree,
            "per_scene": self.per_scene,
        }


def replay_statistical(
    suite,
    policy,
    steps: int | None = None,
    key=None,
    progress: Callable[[int, int, float], None] | None = None,
    step_kernel: bool = False,
    rules: Rules = DEFAULT,
) -> StatisticalReport:
    """SPEC 6.2's statistical check: the random scenes of ``suite`` in JAX (one
    vmapped rollout, in the current precision: float32 is the speed path) and
    in PyBullet (each from its own float64 start); the paired differences
    JAX - PyBullet of survivors and mean leader distance with their 95 %
    intervals. The engines agree when every interval contains zero, so it
    needs at least two random scenes (one has no interval)."""
    import jax

    from ..results.evaluation import Suite, evaluate, paired

    if isinstance(suite, str):
        suite = Suite.named(suite)
    if not isinstance(suite, Suite):
        raise ValueError(f"suite must be a Suite or a suite's name, got {type(suite).__name__}")
    steps, _, key = _checked(steps, None, key, 0.0)
    rand = dataclasses.replace(suite, reference=False)
    if rand.scenes < 2:
        raise ValueError(f"the statistical check needs at least 2 random scenes for an interval, got {rand.scenes}")
    ev = evaluate([("policy", policy)], rand, steps=steps, step_kernel=step_kernel, rules=rules)
    jax_rows = ev.results[0].per_scene
    scenes, paths = rand.build()
    rows, t_start = [], time.perf_counter()
    for k, (scene, path) in enumerate(zip(scenes, paths)):
        with BulletFlockEnv(scene, path, visuals=False, rules=rules) as bullet:
            run = run_bullet(bullet, policy, steps if steps is not None else len(path), key)
        b = run.summary()
        j = jax_rows[k]
        rows.append(
            {
                "scene": j["scene"],
                "alive_end_jax": j["alive_end"],
                "alive_end_pybullet": b["alive_end"],
                "mean_leader_distance_jax": j["mean_leader_distance"],
                "mean_leader_distance_pybullet": b["mean_leader_distance"],
                "steps_jax": j["steps"],
                "steps_pybullet": b["steps"],
            }
        )
        if progress is not None:
            progress(k + 1, len(scenes), time.perf_counter() - t_start)
    diffs = {
        m: paired([r[f"{m}_jax"] for r in rows], [r[f"{m}_pybullet"] for r in rows])
        for m in ("alive_end", "mean_leader_distance")
    }
    precision = "float64" if jax.config.jax_enable_x64 else "float32"
    return StatisticalReport(rand.describe(), rows, diffs, precision)
