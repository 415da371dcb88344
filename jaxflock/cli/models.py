"""``jaxflock models``: the trained models shipped in this install."""

from __future__ import annotations

import os

from ..learning.shipped import MODELS_DIR, read_meta, shipped_models


def run(args) -> int:
    names = shipped_models()
    if not names:
        print("no trained models are shipped in this install")
        return 0
    print(
        f"{'model':16s} {'approach':9s} {'set':6s} {'drone-steps':>12s}  "
        "validation suite: alive, leader distance, score"
    )
    for name in names:
        meta = read_meta(os.path.join(MODELS_DIR, name))
        v = meta.get("validation") or {}
        cells = f"{v['alive_end']['mean']:.1f}, {v['mean_leader_distance']['mean']:.2f}, {v['score']:.2f}" if v else "-"
        print(
            f"{name:16s} {meta['config']['approach']:9s} {meta['config']['training_set']:6s} "
            f"{meta.get('drone_steps', 0):>12,}  {cells}"
        )
    print(f"(in {MODELS_DIR}; results: docs/results.md)")
    return 0
