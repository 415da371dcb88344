"""Plots of an evaluation (:class:`jaxflock.results.evaluation.Evaluation`): what
``jaxflock evaluate`` writes next to ``evaluation.json``."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from ..viz import plot_band_lines, plot_per_scene

if TYPE_CHECKING:
    from .evaluation import Evaluation

EVALUATION_PLOTS = ("survivors.png", "leader_distance.png", "survivors_per_scene.png")


def plot_evaluation(ev: Evaluation, out_dir: str) -> list[str]:
    """Survivors over time, leader distance over time (mean over the random
    scenes with its 95 % band, one line per policy) and survivors per scene."""
    s = ev.suite
    lo = 1 if s.reference else 0
    files = [os.path.join(out_dir, f) for f in EVALUATION_PLOTS]
    label = f"suite {s.name}, random-{s.scenes}, mean and 95 % band"
    plot_band_lines(
        {r.name: r.alive[:, lo:] for r in ev.results},
        files[0],
        f"Drones alive ({label})",
        f"drones alive (of {ev.n_drones})",
        ylim=(0, ev.n_drones + 1),
    )
    plot_band_lines(
        {r.name: r.leader_distance[:, lo:] for r in ev.results}, files[1], f"Mean leader distance ({label})", "units"
    )
    plot_per_scene(
        {r.name: [x["alive_end"] for x in r.random(s)] for r in ev.results},
        {r.name: (r.per_scene[0]["alive_end"] if s.reference else None) for r in ev.results},
        files[2],
        f"Drones alive at the end per scene (suite {s.name}, random-{s.scenes})",
        f"drones alive at end (of {ev.n_drones})",
    )
    return files
