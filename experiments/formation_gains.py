"""The formation rule's gains, one at a time, on the validation suite.

    python experiments/formation_gains.py      # about 1 minute on 2 cores

Each row changes one gain of ``jaxflock.task.formation.Formation()`` and runs the
rule on the validation suite (16 random scenes on the training paths, keys
``PRNGKey(20000 + k)``, 750 obstacles; never the test suite). The default
gains are the ones this table was used to choose. Writes
``docs/results/formation_gains.json`` and the markdown table
``docs/results/formation_gains.md`` that ``docs/formation.md`` quotes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(os.path.dirname(HERE), "docs", "results")
VARIATIONS = {
    "heading": (0.0, 0.5),
    "pursuit": (0.0, 0.01, 0.1),
    "lateral": (0.0, 0.02, 0.1),
    "avoidance": (0.0, 1.0),
    "spacing": (0.5, 2.0),
    "repulsion": (0.0, 0.3, 3.0),
}


def main(argv=None) -> int:
    from jaxflock.runtime import enable_compilation_cache, machine_info, quiet_cache_warnings

    quiet_cache_warnings()
    enable_compilation_cache()
    from jaxflock.results.evaluation import Suite, evaluate
    from jaxflock.results.experiment import selection_score
    from jaxflock.task.formation import Formation
    from jaxflock.task.policies import FormationPolicy

    t0 = time.perf_counter()
    default = Formation()
    rows = [("defaults", default)] + [
        (f"{name} = {v:g}", dataclasses.replace(default, **{name: v})) for name, vs in VARIATIONS.items() for v in vs
    ]
    suite = Suite.named("validation", scenes=16)
    ev = evaluate([(label, FormationPolicy.of(f)) for label, f in rows], suite, baseline="defaults")
    out = {"machine": machine_info(), "suite": suite.describe(), "defaults": dataclasses.asdict(default), "rows": []}
    for (label, f), r in zip(rows, ev.results):
        s = r.random_summary(suite)
        out["rows"].append(
            {
                "change": label,
                "gains": dataclasses.asdict(f),
                "alive_end": s["alive_end"],
                "mean_leader_distance": s["mean_leader_distance"],
                "removed": {k: v["mean"] for k, v in s["collisions"].items()},
                "score": selection_score(s["alive_end"]["mean"], s["mean_leader_distance"]["mean"]),
                "paired_vs_defaults": ev.paired_vs_baseline(label),
            }
        )
    out["seconds"] = time.perf_counter() - t0
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, "formation_gains.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    lines = [
        "| change from the defaults | alive (of 30) | leader distance | removed by drone / obstacle / floor | "
        "paired vs defaults: alive | paired: distance |",
        "|---|---|---|---|---|---|",
    ]
    for row in out["rows"]:
        a, d, p, rm = row["alive_end"], row["mean_leader_distance"], row["paired_vs_defaults"], row["removed"]
        cell = lambda c, k=1: f"{c['mean']:.{k}f} [{c['ci_low']:.{k}f}, {c['ci_high']:.{k}f}]"  # noqa: E731
        lines.append(
            f"| {row['change']} | {cell(a)} | {cell(d, 2)} | {rm['drone']:.1f} / {rm['obstacle']:.1f} / "
            f"{rm['floor']:.1f} | {'-' if p is None else cell(p['alive_end'])} | "
            f"{'-' if p is None else cell(p['mean_leader_distance'], 2)} |"
        )
    with open(os.path.join(OUT, "formation_gains.md"), "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"{out['seconds']:.0f} s; wrote {OUT}/formation_gains.json and .md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
