"""``jaxflock models``: the trained models shipped in this install."""

from __future__ import annotations

import os

from ..learning.shipped import MODELS_DIR, read_meta, shipped_models


def _row(name: str) -> str:
    """One model's line of the table, or a ValueError naming its file."""
    where = os.path.join(MODELS_DIR, name, "model.json")
    meta = read_meta(os.path.join(MODELS_DIR, name))
    config = meta["config"]
    try:
        approach, training_set = str(config["approach"]), str(config["training_set"])
        steps = meta.get("drone_steps", 0)
        v = meta.get("validation") or {}
        cells = (
            f"{float(v['alive_end']['mean']):.1f}, {float(v['mean_leader_distance']['mean']):.2f}, "
            f"{float(v['score']):.2f}"
            if v
            else "-"
        )
        return f"{name:16s} {approach:9s} {training_set:6s} {int(steps):>12,}  {cells}"
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"model file {where!r} is malformed ({type(err).__name__}: {err})") from None


def run(args) -> int:
    names = shipped_models()
    if not names:
        print("no trained models are shipped in this install")
        return 0
    rows = [_row(name) for name in names]  # all checked before the first line is printed
    print(
        f"{'model':16s} {'approach':9s} {'set':6s} {'drone-steps':>12s}  "
        "validation suite: alive, leader distance, score"
    )
    for row in rows:
        print(row)
    print(f"(in {MODELS_DIR}; results: docs/results.md)")
    return 0
