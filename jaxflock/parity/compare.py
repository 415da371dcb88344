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
import math
import time
from typing import Callable

import numpy as np

from ..dynamics import KIND_NAMES
from ..env import FlockEnv
from .bullet_env import BulletFlockEnv

Event = tuple[int, int, str]


@dataclasses.dataclass
class EngineRun:
    """One engine's record of an episode ([S] per step, [S, N, 3] positions)."""

    pos: np.ndarray
    alive: np.ndarray
    removed_at: np.ndarray
    removal_kind: np.ndarray
    step_seconds: np.ndarray
    n_drones: int

    @property
    def steps(self) -> int:
        return int(self.pos.shape[0])

    def events(self) -> list[Event]:
        return _window_events(self.removed_at, self.removal_kind, 0, math.inf)

    def summary(self) -> dict:
        """The paper's three numbers and the collisions by kind."""
        members = self.alive[:, 1:]
        dist = np.linalg.norm(self.pos[:, 1:] - self.pos[:, :1], axis=-1)
        per_step = [d[m].mean() for d, m in zip(dist, members) if m.any()]
        alive_before = np.concatenate([[self.n_drones], self.alive.sum(axis=1)[:-1]])
        counts = {name: 0 for name in KIND_NAMES[1:]}
        for _, _, kind in self.events():
            counts[kind] += 1
        return {
            "steps": self.steps,
            "alive_end": int(self.alive[-1].sum()) if self.steps else self.n_drones,
            "update_ms": float(np.mean(1e3 * self.step_seconds / alive_before)) if self.steps else None,
            "mean_leader_distance": float(np.mean(per_step)) if per_step else None,
            "collisions": counts,
        }


@dataclasses.dataclass
class ParityReport:
    jax: EngineRun
    pybullet: EngineRun
    tolerance: float
    precision: str

    @property
    def steps(self) -> int:
        return min(self.jax.steps, self.pybullet.steps)

    def position_error(self) -> np.ndarray:
        """[S] largest position difference over drones alive in both engines."""
        s = self.steps
        both = self.jax.alive[:s] & self.pybullet.alive[:s]
        err = np.linalg.norm(self.jax.pos[:s] - self.pybullet.pos[:s], axis=-1)
        return np.where(both.any(axis=1), np.max(np.where(both, err, 0.0), axis=1), 0.0)

    @property
    def max_position_error(self) -> float:
        err = self.position_error()
        return float(err.max()) if err.size else 0.0

    @property
    def events_agree(self) -> bool:
        return self.jax.events() == self.pybullet.events() and self.jax.steps == self.pybullet.steps

    @property
    def agree(self) -> bool:
        return self.events_agree and self.max_position_error <= self.tolerance

    def first_disagreement(self) -> dict | None:
        a, b = self.jax.events(), self.pybullet.events()
        for ea, eb in zip(a, b):
            if ea != eb:
                return {"jax": ea, "pybullet": eb}
        if len(a) != len(b):
            longer = a if len(a) > len(b) else b
            return {"only_in": "jax" if len(a) > len(b) else "pybullet", "event": longer[min(len(a), len(b))]}
        return None

    def to_json(self) -> dict:
        return {
            "steps": self.steps,
            "precision": self.precision,
            "tolerance": self.tolerance,
            "max_position_error": self.max_position_error,
            "events_jax": [list(e) for e in self.jax.events()],
            "events_pybullet": [list(e) for e in self.pybullet.events()],
            "events_agree": self.events_agree,
            "first_disagreement": self.first_disagreement(),
            "alive_end_jax": self.jax.summary()["alive_end"],
            "alive_end_pybullet": self.pybullet.summary()["alive_end"],
            "agree": self.agree,
            "jax": self.jax.summary(),
            "pybullet": self.pybullet.summary(),
        }


def run_jax(env: FlockEnv, policy, steps: int | None, key, chunk: int = 250) -> EngineRun:
    run = env.rollout(policy, steps=steps, key=key, chunk=chunk, record_positions=True)
    active = run.metrics["active"].astype(bool)
    s = int(active.sum())
    final = run.final_state
    return EngineRun(
        pos=np.asarray(run.metrics["pos"][:s], dtype=np.float64),
        alive=np.asarray(run.metrics["alive_mask"][:s], dtype=bool),
        removed_at=np.asarray(final.removed_at),
        removal_kind=np.asarray(final.removal_kind),
        step_seconds=np.repeat(run.chunk_seconds / run.chunk, run.chunk)[:s],
        n_drones=env.n_drones,
    )


def run_bullet(
    bullet: BulletFlockEnv,
    policy,
    steps: int,
    key=None,
    progress: Callable[[int, int, float], None] | None = None,
    on_step: Callable[[int], None] | None = None,
) -> EngineRun:
    pos, alive, seconds = [], [], []
    start = time.perf_counter()
    for t in range(steps):
        if bullet.done:
            break
        t0 = time.perf_counter()
        bullet.step(policy, key)
        seconds.append(time.perf_counter() - t0)
        p, _ = bullet.poses()
        pos.append(p)
        alive.append(bullet.alive)
        if on_step is not None:
            on_step(t)
        if progress is not None:
            progress(t + 1, steps, time.perf_counter() - start)
    n = bullet.n
    return EngineRun(
        pos=np.asarray(pos).reshape(-1, n, 3),
        alive=np.asarray(alive).reshape(-1, n),
        removed_at=bullet.removed_at.copy(),
        removal_kind=bullet.removal_kind.copy(),
        step_seconds=np.asarray(seconds),
        n_drones=n,
    )


def replay(
    scene,
    path,
    policy,
    steps: int | None = None,
    key=None,
    tolerance: float = 1e-3,
    bullet: BulletFlockEnv | None = None,
    progress=None,
    on_step=None,
    step_kernel: bool = False,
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
    """
    import jax

    env = FlockEnv(scene, path, step_kernel=step_kernel)
    start = env.reset()
    key = jax.random.PRNGKey(0) if key is None else key
    jax_run = run_jax(env, policy, steps, key)
    own = bullet is None
    bullet = bullet or BulletFlockEnv(scene, path, visuals=False)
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
def _window_events(removed_at: np.ndarray, removal_kind: np.ndarray, start: int, stop: int) -> list[Event]:
    return sorted(
        (int(t), int(i), KIND_NAMES[int(k)])
        for i, (t, k) in enumerate(zip(removed_at, removal_kind))
        if start <= t < stop and k > 0
    )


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
    tolerance: float = 1e-6,
    bullet: BulletFlockEnv | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    on_step: Callable[[int], None] | None = None,
    step_kernel: bool = False,
) -> WindowReport:
    """Run ``policy`` through a whole episode in JAX; every ``window`` steps
    restart PyBullet from the JAX snapshot and compare the next window.

    A window agrees when both engines remove the same drones at the same steps
    with the same kinds, run the same number of steps, and every drone alive
    in both stays within ``tolerance`` (SPEC 6.2: 1e-6 in float64).
    """
    import jax

    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"window must be a positive integer, got {window!r}")
    env = FlockEnv(scene, path, step_kernel=step_kernel)
    state = env.reset()
    key = jax.random.PRNGKey(0) if key is None else key
    total = len(env.paths[0]) - int(state.t)
    if steps is not None:
        total = min(total, int(steps))
    chunk = env.compile_chunk(policy, window, state, key, record=True)
    own = bullet is None
    bullet = bullet or BulletFlockEnv(scene, path, visuals=False)
    rows, jax_pos, jax_alive, seconds = [], [], [], []
    done_steps, t_start = 0, time.perf_counter()
    try:
        while done_steps < total and not bool(state.done):
            n = min(window, total - done_steps)
            t0 = int(state.t)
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


# the statistical check (SPEC 6.2) lives in its own module; its names are the harness's too
from .statistical import StatisticalReport, replay_statistical  # noqa: E402, F401
