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
        return sorted((int(t), int(i), KIND_NAMES[int(k)])
                      for i, (t, k) in enumerate(zip(self.removed_at, self.removal_kind)) if t >= 0 and k > 0)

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


def run_bullet(bullet: BulletFlockEnv, policy, steps: int, key=None,
               progress: Callable[[int, int, float], None] | None = None,
               on_step: Callable[[int], None] | None = None) -> EngineRun:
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


def replay(scene, path, policy, steps: int | None = None, key=None, tolerance: float = 1e-3,
           bullet: BulletFlockEnv | None = None, progress=None, on_step=None) -> ParityReport:
    """Run ``policy`` in both engines from the same start and compare.

    Args:
      scene, path: what both engines are built from.
      policy: a policy object (``BoidsPolicy``, a trained policy).
      steps: stop early (default: the whole episode).
      tolerance: largest position error still counted as agreement.
      bullet: an existing reference environment to reuse (it is reset).
      progress: ``progress(done, total, seconds)`` after each PyBullet step.
      on_step: ``on_step(t)`` after each PyBullet step (camera, video frames).
    """
    import jax

    env = FlockEnv(scene, path)
    start = env.reset()
    key = jax.random.PRNGKey(0) if key is None else key
    jax_run = run_jax(env, policy, steps, key)
    own = bullet is None
    bullet = bullet or BulletFlockEnv(scene, path, visuals=False)
    try:
        bullet.set_state(np.asarray(start.pos, np.float64), np.asarray(start.dir, np.float64),
                         np.asarray(start.alive), float(start.yaw), float(start.pitch), int(start.t))
        budget = steps if steps is not None else len(env.paths[0]) - int(start.t)
        bullet_run = run_bullet(bullet, policy, budget, key, progress, on_step)
    finally:
        if own:
            bullet.close()
    precision = "float64" if jax.config.jax_enable_x64 else "float32"
    return ParityReport(jax_run, bullet_run, tolerance, precision)
