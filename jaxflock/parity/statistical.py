"""SPEC 6.2's statistical check of the parity harness: JAX against PyBullet
over the random scenes of a suite, paired on the same scenes."""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from .bullet_env import BulletFlockEnv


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
) -> StatisticalReport:
    """SPEC 6.2's statistical check: the random scenes of ``suite`` in JAX (one
    vmapped rollout, in the current precision: float32 is the speed path) and
    in PyBullet (each from its own float64 start); the paired differences
    JAX - PyBullet of survivors and mean leader distance with their 95 %
    intervals. The engines agree when every interval contains zero."""
    import jax

    from ..evaluation import evaluate, paired
    from .compare import run_bullet  # here: compare imports this module at its end

    rand = dataclasses.replace(suite, reference=False)
    key = jax.random.PRNGKey(0) if key is None else key
    ev = evaluate([("policy", policy)], rand, steps=steps, step_kernel=step_kernel)
    jax_rows = ev.results[0].per_scene
    scenes, paths = rand.build()
    rows, t_start = [], time.perf_counter()
    for k, (scene, path) in enumerate(zip(scenes, paths)):
        with BulletFlockEnv(scene, path, visuals=False) as bullet:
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
