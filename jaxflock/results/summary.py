"""One rollout's summary, as ``jaxflock simulate`` reports it: the paper's
numbers of one environment, or their mean and standard deviation over
several, and the per-step series behind ``series.json`` and the SPEC 6 plots.
Published numbers come from evaluation suites (:mod:`jaxflock.results.evaluation`).
"""

from __future__ import annotations

import numpy as np

from ..sim.dynamics import KIND_NAMES


def _stats(values):
    vals = [v for v in values if v is not None]
    if not vals:
        return None, None
    return float(np.mean(vals)), float(np.std(vals))


def summarise(per_env: list[dict], base: dict) -> dict:
    """``base`` plus the paper's numbers of a rollout: one environment's values,
    or the mean and standard deviation over several (``per_env`` kept)."""
    out = dict(base)
    for key in ("steps", "alive_end", "update_ms", "mean_leader_distance"):
        mean, std = _stats([e[key] for e in per_env])
        out[key] = mean if len(per_env) > 1 else per_env[0][key]
        if len(per_env) > 1:
            out[key + "_std"] = std
    out["collisions"] = {
        k: float(np.mean([e["collisions"][k] for e in per_env])) if len(per_env) > 1 else per_env[0]["collisions"][k]
        for k in per_env[0]["collisions"]
    }
    out["leader_removed"] = int(sum(bool(e.get("leader_removed")) for e in per_env))
    if len(per_env) > 1:
        out["per_env"] = per_env
    return out


def series_dict(run, chunk: int) -> dict:
    """Per-step series of a rollout for ``series.json`` and the SPEC 6 plots."""
    m = {k: (v if run.batched else v[:, None, ...]) for k, v in run.metrics.items()}
    steps = np.arange(1, m["alive"].shape[0] + 1)
    collided = np.cumsum(m["removed"][..., 1:].sum(axis=-1) * m["active"], axis=0)
    dist = np.where(m["members_alive"] > 0, m["leader_distance"], np.nan)
    ms = run.update_ms_per_step()

    def rows(a):  # [S, E] -> per env lists, NaN -> None
        return [[None if not np.isfinite(v) else float(v) for v in a[:, e]] for e in range(a.shape[1])]

    return {
        "timing": (
            f"timed per chunk of {chunk} steps around one jitted lax.scan (compile excluded); "
            "update_ms at a step = chunk wall time / chunk steps / drones updated at that step, "
            "summed over environments"
        ),
        "step": steps.tolist(),
        "alive": np.nanmean(m["alive"], axis=1).tolist(),
        "collided": np.nanmean(collided, axis=1).tolist(),
        "removed_by_kind": {k: m["removed"][..., i].sum(axis=1).tolist() for i, k in enumerate(KIND_NAMES) if i},
        "leader_distance": [
            None if not np.isfinite(v) else float(v)
            for v in (np.nanmean(dist, axis=1) if np.isfinite(dist).any() else dist[:, 0])
        ],
        "update_ms": [None if not np.isfinite(v) else float(v) for v in ms],
        "per_env": {
            "alive": rows(m["alive"].astype(float)),
            "collided": rows(collided.astype(float)),
            "leader_distance": rows(dist),
        },
    }
