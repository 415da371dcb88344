"""The statistics of SPEC 6.1: a mean with its Student t interval over the
random scenes of a suite, and paired differences on the same scenes.

Intervals are Student t intervals of the mean (``n - 1`` degrees of freedom).
"A beats B" means the 95 % interval of the per-scene differences A - B lies
above zero.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def mean_ci(values: Sequence[float], level: float = 0.95) -> dict:
    """Mean with its Student t interval; ``ci_*`` are None for fewer than 2 values."""
    from scipy import stats

    x = np.asarray([v for v in values if v is not None], dtype=np.float64)
    n = int(x.size)
    if n == 0:
        return {"mean": None, "ci_low": None, "ci_high": None, "n": 0}
    mean = float(x.mean())
    if n < 2:
        return {"mean": mean, "ci_low": None, "ci_high": None, "n": n}
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return {"mean": mean, "ci_low": mean - half, "ci_high": mean + half, "n": n}


def verdict(ci: dict) -> str:
    """``above`` / ``below`` when the interval excludes zero on that side, else ``contains 0``."""
    if ci["ci_low"] is None:
        return "n/a"
    if ci["ci_low"] > 0:
        return "above 0"
    if ci["ci_high"] < 0:
        return "below 0"
    return "contains 0"


def paired(a: Sequence, b: Sequence) -> dict:
    """Mean and interval of the per-scene differences a - b (scenes where both exist)."""
    diffs = [x - y for x, y in zip(a, b) if x is not None and y is not None]
    out = mean_ci(diffs)
    out["verdict"] = verdict(out)
    return out
