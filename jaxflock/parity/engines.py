"""Each engine's record of one episode, and running a policy in each: the
pieces the parity harness (:mod:`jaxflock.parity.compare`) compares."""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import numpy as np

from ..sim.dynamics import KIND_NAMES
from ..task.env import FlockEnv
from .bullet_env import BulletFlockEnv

Event = tuple[int, int, str]


def _window_events(removed_at: np.ndarray, removal_kind: np.ndarray, start: int, stop: int) -> list[Event]:
    return sorted(
        (int(t), int(i), KIND_NAMES[int(k)])
        for i, (t, k) in enumerate(zip(removed_at, removal_kind))
        if start <= t < stop and k > 0
    )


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
