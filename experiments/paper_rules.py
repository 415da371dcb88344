"""The paper's rules (SPEC 7) against ours: Table 2 under both rule sets, the
decomposition of the survivor gap, and the shipped models under the paper's rules.

    python experiments/paper_rules.py            # the full run (test suite: reference + random-32)
    python experiments/paper_rules.py --quick    # a smoke run: 2 scenes, 300 steps
    python experiments/paper_rules.py --page-only
    python experiments/paper_rules.py --parity-only    # only the PyBullet windows (about 3 minutes)
    python experiments/paper_rules.py --train    # first: the model trained under the paper's rules

Writes ``docs/results/paper_rules.json`` and ``docs/results/paper_rules.md``
(the page section ``docs/rules.md`` links to), from the test suite only.

1. Boids options 1-4 under the default rules, each of the five switches of
   :class:`jaxflock.Rules` alone, all together (``paper``), and the two rule
   sets as they were before SPEC 3.3's amendment (avoidance of obstacles
   only); each rule set paired against the default on the same scenes.
2. The 15 shipped models and the best boids option under ``paper`` rules
   (does the ranking of the approaches change?).
3. ``vector1_small_paper`` (``experiments/paper_rules/``), movement vector I
   trained and selected under the paper's rules, under both rule sets.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
OUT_JSON = os.path.join(ROOT, "docs", "results", "paper_rules.json")
OUT_MD = os.path.join(ROOT, "docs", "results", "paper_rules.md")
PAPER_DIR = os.path.join(HERE, "paper_rules")
PAPER_MODEL = os.path.join(PAPER_DIR, "models", "vector1_small_paper")
RULE_SETS = (
    "default",  # avoidance of obstacles and drones (SPEC 3.3 as amended on 2026-12-20)
    "avoidance=obstacles",  # the default before the amendment
    "avoidance=bodies",
    "contacts=boxes",
    "removal=one-sided",
    "update=sequential",
    "leader=exposed",
    "contacts=boxes,removal=one-sided",
    "paper",  # all five switches
    "contacts=boxes,removal=one-sided,update=sequential,leader=exposed,avoidance=obstacles",  # the paper's, before
)
BOIDS = ("boids:1", "boids:2", "boids:3", "boids:4")


def run(quick: bool) -> dict:
    import jaxflock
    from jaxflock.learning import shipped
    from jaxflock.results import evaluation
    from jaxflock.runtime import machine_info

    suite = evaluation.Suite.named("test", scenes=2 if quick else 32)
    steps = 300 if quick else None
    out = {"suite": suite.describe(), "steps_limit": steps, "machine": machine_info(), "boids": {}, "models": None}
    per_scene = {}
    for name in RULE_SETS:
        rules = jaxflock.Rules.parse(name)
        t0 = time.perf_counter()
        ev = evaluation.evaluate([(b, evaluation.parse_policy(b)) for b in BOIDS], suite, steps=steps, rules=rules)
        data = ev.to_json()
        out["boids"][rules.name] = {
            "rules": rules.as_dict(),
            "seconds": time.perf_counter() - t0,
            "policies": {p["name"]: _summary(p) for p in data["policies"]},
        }
        per_scene[rules.name] = {p["name"]: p["per_scene"] for p in data["policies"]}
        print(f"{rules.name}: {time.perf_counter() - t0:.0f}s", file=sys.stderr, flush=True)
    base = per_scene["default"]
    for name, block in out["boids"].items():
        for b in BOIDS:
            block["policies"][b]["paired_vs_default"] = _paired(per_scene[name][b], base[b], suite.reference)
    models = [(m, evaluation.parse_policy(m)) for m in shipped.shipped_models()]
    if os.path.isdir(PAPER_MODEL):
        models.append(("vector1_small_paper", evaluation.parse_policy(PAPER_MODEL)))
        ev = evaluation.evaluate(
            [("boids:2", evaluation.parse_policy("boids:2")), models[-1]], suite, steps=steps, baseline="boids:2"
        )
        out["paper_model_default_rules"] = {
            p["name"]: {**_summary(p), "paired_vs_baseline": p["paired_vs_baseline"]} for p in ev.to_json()["policies"]
        }
    t0 = time.perf_counter()
    ev = evaluation.evaluate(
        [("boids:2", evaluation.parse_policy("boids:2"))] + models,
        suite,
        steps=steps,
        baseline="boids:2",
        rules=jaxflock.Rules.paper(),
    )
    data = ev.to_json()
    out["models"] = {
        "rules": "paper",
        "baseline": "boids:2",
        "seconds": time.perf_counter() - t0,
        "policies": {
            p["name"]: {**_summary(p), "paired_vs_baseline": p["paired_vs_baseline"]} for p in data["policies"]
        },
    }
    return out


def parity() -> list[dict]:
    """Whole episodes of boids options 1-4 on ``test`` at 750 and 1500 obstacles
    under the paper's rules, float64, PyBullet re-synchronised every 100 steps."""
    import jax

    import jaxflock
    from jaxflock.parity.compare import replay_windows

    rows = []
    with jax.enable_x64(True):
        for m in (750, 1500):
            scene = jaxflock.Scene.reference(m)
            for k in (1, 2, 3, 4):
                t0 = time.perf_counter()
                rep = replay_windows(
                    scene, "test", jaxflock.BoidsPolicy.option(k), window=100, rules=jaxflock.Rules.paper()
                )
                lost = not bool(rep.jax.alive[-1, 0])
                rows.append(
                    {
                        "obstacles": m,
                        "option": k,
                        "windows": rep.windows,
                        "windows_agree": rep.windows_agree,
                        "max_window_position_error": rep.max_window_position_error,
                        "removal_events": int(sum(len(r["events_jax"]) for r in rep.rows)),
                        "steps": int(sum(r["steps"] for r in rep.rows)),
                        "leader_removed_at": int(rep.jax.removed_at[0]) if lost else None,
                        "seconds": time.perf_counter() - t0,
                    }
                )
                print(f"parity {m} option {k}: {rows[-1]['windows_agree']}/{rows[-1]['windows']}", file=sys.stderr)
    return rows


def train() -> None:
    from jaxflock.results.experiment import load_experiment, run_experiment

    exp = load_experiment(os.path.join(PAPER_DIR, "vector1_small_paper.toml"))
    run_experiment(
        exp, os.path.join(HERE, "runs"), os.path.join(PAPER_DIR, "models"), os.path.join(PAPER_DIR, "results")
    )


def _summary(p: dict) -> dict:
    rand = p["random"]
    lost = sum(bool(r.get("leader_removed")) for r in p["per_scene"] if r["scene"] != "reference")
    return {
        "reference": p["reference"],
        "alive_end": rand["alive_end"],
        "mean_leader_distance": rand["mean_leader_distance"],
        "collisions": rand["collisions"],
        "leader_removed_random": lost,
        "reference_leader_removed": next(
            (r["leader_removed"] for r in p["per_scene"] if r["scene"] == "reference"), None
        ),
        "paper_table2": p["paper_table2"],
    }


def _paired(rows, base_rows, reference: bool) -> dict:
    from jaxflock.results.statistics import paired

    rows = [r for r in rows if r["scene"] != "reference"]
    base_rows = [r for r in base_rows if r["scene"] != "reference"]
    return {m: paired([r[m] for r in rows], [r[m] for r in base_rows]) for m in ("alive_end", "mean_leader_distance")}


def _ci(c: dict, digits: int = 1) -> str:
    if c is None or c.get("mean") is None:
        return "-"
    if c.get("ci_low") is None:
        return f"{c['mean']:.{digits}f}"
    return f"{c['mean']:.{digits}f} [{c['ci_low']:.{digits}f}, {c['ci_high']:.{digits}f}]"


def page(data: dict) -> str:
    k = data["suite"]["scenes"]
    lines = [
        "<!-- generated by experiments/paper_rules.py from paper_rules.json; do not edit -->",
        f"Test suite: path `test`, 750 obstacles, the reference scene and random-{k} (float32, "
        f"{data['machine'].get('cpu', 'this machine')}). `python experiments/paper_rules.py`.",
        "",
        "### Table 2 under each rule set (boids options 1-4)",
        "",
        f"Alive at the end of 30, random-{k} mean [95 % CI]; the reference scene in brackets; "
        "leader: episodes (of the random ones) that lost the leader.",
        "",
        "| rules | " + " | ".join(BOIDS) + " |",
        "|---|" + "---|" * len(BOIDS),
    ]
    paper = data["boids"]["default"]["policies"]
    lines.append(
        "| paper (its code, its path) | " + " | ".join(str(paper[b]["paper_table2"]["alive_end"]) for b in BOIDS) + " |"
    )
    for name, block in data["boids"].items():
        cells = []
        for b in BOIDS:
            p = block["policies"][b]
            ref = p["reference"]["alive_end"] if p["reference"] else "-"
            lost = f"; leader {p['leader_removed_random']}" if block["rules"]["leader"] == "exposed" else ""
            cells.append(f"{_ci(p['alive_end'])} ({ref}{lost})")
        lines.append(f"| `{name}` | " + " | ".join(cells) + " |")
    lines += [
        "",
        "### Leader distance under each rule set",
        "",
        "| rules | " + " | ".join(BOIDS) + " |",
        "|---|" + "---|" * len(BOIDS),
    ]
    lines.append(
        "| paper (its code, its path) | "
        + " | ".join(f"{paper[b]['paper_table2']['mean_leader_distance']:.2f}" for b in BOIDS)
        + " |"
    )
    for name, block in data["boids"].items():
        lines.append(
            f"| `{name}` | " + " | ".join(_ci(block["policies"][b]["mean_leader_distance"], 2) for b in BOIDS) + " |"
        )
    lines += [
        "",
        "### The survivor gap, decomposed: each rule set minus the default, paired on the same scenes",
        "",
        "| rules | " + " | ".join(BOIDS) + " |",
        "|---|" + "---|" * len(BOIDS),
    ]
    for name, block in data["boids"].items():
        if name == "default":
            continue
        lines.append(
            f"| `{name}` | "
            + " | ".join(_ci(block["policies"][b]["paired_vs_default"]["alive_end"]) for b in BOIDS)
            + " |"
        )
    models = data["models"]
    lines += [
        "",
        "### The shipped models under the paper's rules",
        "",
        f"Paired against boids:2 on the same scenes (alive, leader distance); random-{k}.",
        "",
        "| policy | alive | leader distance | leader lost | paired alive | paired distance |",
        "|---|---|---|---|---|---|",
    ]
    for name, p in models["policies"].items():
        pv = p.get("paired_vs_baseline") or {}
        lines.append(
            f"| {name} | {_ci(p['alive_end'])} | {_ci(p['mean_leader_distance'], 2)} | {p['leader_removed_random']} | "
            f"{_ci(pv.get('alive_end'))} | {_ci(pv.get('mean_leader_distance'), 2)} |"
        )
    if data.get("parity"):
        lines += [
            "",
            "### PyBullet under the paper's rules: whole episodes, windows of 100 (float64)",
            "",
            "| obstacles | option | windows agree | removals | max error | steps | leader removed at |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in data["parity"]:
            lines.append(
                f"| {r['obstacles']} | {r['option']} | {r['windows_agree']} of {r['windows']} | {r['removal_events']} | "
                f"{r['max_window_position_error']:.1e} | {r['steps']} | {r['leader_removed_at'] if r['leader_removed_at'] is not None else '-'} |"
            )
    extra = data.get("paper_model_default_rules")
    if extra:
        lines += [
            "",
            "### The model trained under the paper's rules, under the default rules",
            "",
            "| policy | alive | leader distance | paired alive | paired distance |",
            "|---|---|---|---|---|",
        ]
        for name, p in extra.items():
            pv = p.get("paired_vs_baseline") or {}
            lines.append(
                f"| {name} | {_ci(p['alive_end'])} | {_ci(p['mean_leader_distance'], 2)} | "
                f"{_ci(pv.get('alive_end'))} | {_ci(pv.get('mean_leader_distance'), 2)} |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--page-only", action="store_true")
    ap.add_argument("--train", action="store_true", help="train, select and export vector1_small_paper, then stop")
    ap.add_argument("--parity-only", action="store_true", help="rerun only the PyBullet windows (into the JSON)")
    ap.add_argument("--out-json", default=OUT_JSON)
    ap.add_argument("--out-md", default=OUT_MD)
    args = ap.parse_args(argv)
    if args.train:
        train()
        return 0
    if args.page_only or args.parity_only:
        with open(args.out_json) as fh:
            data = json.load(fh)
        if args.parity_only:
            data["parity"] = parity()
            with open(args.out_json, "w") as fh:
                json.dump(data, fh, indent=1)
    else:
        data = run(args.quick)
        if not args.quick:
            data["parity"] = parity()
        with open(args.out_json, "w") as fh:
            json.dump(data, fh, indent=1)
    with open(args.out_md, "w") as fh:
        fh.write(page(data))
    print(f"wrote {args.out_json} and {args.out_md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
