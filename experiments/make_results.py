"""Generate ``docs/results.md`` and its figures from the shipped models.

    python experiments/make_results.py            # the full page (about 15 minutes on 2 cores)
    python experiments/make_results.py --quick    # a smoke run: few scenes, short episodes, no PyBullet

Steps, each from the shipped models in ``jaxflock/data/models`` and their
records in ``experiments/results``:

1. the best boids option, chosen on the validation suite (same score as
   the models' selection);
2. the test suite (reference + random-K, SPEC 6.1) for boids options 1-4 and
   every shipped model, paired against that boids option;
3. the best model of each approach, chosen by its validation score (never
   the test suite), flown through 0-1500 obstacles (test path, random-S);
4. the paper's Figures 4-7 panels of those models on the reference scene;
5. every shipped model replayed in PyBullet on the reference test scene in
   windows of 100 steps, the first 2,000 steps by default (``jaxflock replay``,
   one process per model; a whole episode takes about 2 minutes per model);
6. learning curves of every model;
7. survivors against leader distance (``experiments/pareto.py``): the
   boids options, a sweep of fixed boids weights, the formation rule and
   every model on the test suite, the Pareto front, issue 23's target for
   the best model, and that model on a fresh autopilot path.

Everything lands in ``results.json`` beside the figures; the page is
written from that file alone (``--page-only`` rewrites it without running).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import pareto

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
APPROACH_TITLES = {
    "weights": "Decentralised weights (paper Table 3)",
    "vector1": "Movement vector I (paper Table 4)",
    "vector2": "Movement vector II (paper Table 5)",
    "central": "Centralised weights (brax ppo.train; the paper has no table)",
    "yawpitch": "Yaw/pitch rates (the paper's future work; no table)",
    "hybrid": "The formation rule plus a learned correction (issue 23; beyond the paper)",
}
#: The paper's figures (SPEC 6): approach -> set -> (alive of 30, leader distance or a range text).
PAPER = {
    "weights": {"small": (27, "10.28"), "big": (4, "40.07"), "combi": (7, "68.13")},
    "vector1": {"small": (19, "284-485"), "big": (27, "284-485"), "combi": (21, "284-485")},
    "vector2": {"small": (1, "-"), "big": (1, "-"), "combi": (1, "-")},
}
SWEEP_COUNTS = (0, 250, 500, 750, 1000, 1250, 1500)


def log(msg: str):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ===================================================================== running
def run_all(args) -> dict:
    import jax

    from jaxflock.learning.shipped import MODELS_DIR, load, read_meta, shipped_models
    from jaxflock.results.evaluation import Suite, evaluate, paired, parse_policy
    from jaxflock.results.experiment import choose, selection_score
    from jaxflock.results.summary import series_dict
    from jaxflock.runtime import machine_info
    from jaxflock.sim.scene import Scene
    from jaxflock.task.env import FlockEnv
    from jaxflock.task.policies import FormationPolicy

    t_all = time.perf_counter()
    steps = args.steps
    models = shipped_models()
    if not models:
        raise SystemExit("no shipped models: run python experiments/train_all.py first")
    records = {}
    for name in models:
        rec_file = os.path.join(args.records, f"{name}.json")
        records[name] = json.load(open(rec_file)) if os.path.exists(rec_file) else None
    out = {
        "machine": machine_info(),
        "scenes": args.scenes,
        "sweep_scenes": args.sweep_scenes,
        "steps_limit": steps,
        "models": {},
    }
    for name in models:
        meta = read_meta(os.path.join(MODELS_DIR, name))
        rec = records[name] or {}
        out["models"][name] = {
            "approach": meta["config"]["approach"],
            "set": meta["config"]["training_set"],
            "drone_steps": meta.get("drone_steps"),
            "validation": meta.get("validation"),
            "train_seconds": rec.get("train_seconds"),
            "candidates": (rec.get("validation") or {}).get("candidates"),
        }

    # 1. the best boids option, on the validation suite
    log("validation suite: boids options 1-4")
    boids = [(f"boids:{k}", parse_policy(f"boids:{k}")) for k in (1, 2, 3, 4)]
    val = evaluate(boids, Suite.named("validation", scenes=args.validation_scenes), steps=steps)
    out["boids_validation"] = {}
    for r in val.results:
        s = r.random_summary(val.suite)
        out["boids_validation"][r.name] = {
            "alive_end": s["alive_end"],
            "mean_leader_distance": s["mean_leader_distance"],
            "score": selection_score(s["alive_end"]["mean"], s["mean_leader_distance"]["mean"]),
        }
    names = list(out["boids_validation"])
    best_boids = names[choose([out["boids_validation"][n] for n in names])]
    most_alive = max(out["boids_validation"], key=lambda n: out["boids_validation"][n]["alive_end"]["mean"])
    out["best_boids"], out["most_surviving_boids"] = best_boids, most_alive
    log(f"best boids option on validation: {best_boids} (most survivors: {most_alive})")

    # 2. the test suite
    suite = Suite.named("test", scenes=args.scenes)
    sweep_policies = pareto.sweep_policies()
    rules = [("formation", FormationPolicy.of())]
    policies = boids + sweep_policies + rules + [(n, load(n)) for n in models]
    log(f"test suite: {len(policies)} policies x {suite.scenes + 1} scenes")
    ev = evaluate(policies, suite, baseline=best_boids, steps=steps, progress=None if args.quiet else _progress())
    out["test"] = ev.to_json()
    if most_alive != best_boids:
        other = {}
        base = ev.result(most_alive).random(suite)
        for r in ev.results:
            if r.name != most_alive:
                other[r.name] = {
                    m: paired([x[m] for x in r.random(suite)], [x[m] for x in base])
                    for m in ("alive_end", "mean_leader_distance")
                }
        out["paired_vs_most_surviving_boids"] = other

    # 3. the best model of each approach (validation score), through 0-1500 obstacles
    def row(name):  # a model's chosen validation row, as the selection read it
        v = out["models"][name]["validation"] or {}
        return {"score": v.get("score", -1e9), "mean_leader_distance": v.get("mean_leader_distance")}

    by_approach = {}
    for name in models:
        by_approach.setdefault(out["models"][name]["approach"], []).append(name)
    best = {a: members[choose([row(n) for n in members])] for a, members in by_approach.items()}
    out["best_per_approach"] = dict(best)
    tops = list(best.values())
    overall = tops[choose([row(n) for n in tops])]
    out["best_model"] = overall
    chosen = [best_boids] + list(best.values())
    by_name = dict(policies)
    sweep = {n: [] for n in chosen}
    counts = SWEEP_COUNTS if not args.quick else (0, 1500)
    for count in counts:
        log(f"obstacle sweep: {count} obstacles, {len(chosen)} policies x {args.sweep_scenes} scenes")
        sw = evaluate(
            [(n, by_name[n]) for n in chosen],
            Suite(name="test", paths=("test",), obstacles=count, scenes=args.sweep_scenes, reference=False),
            baseline=best_boids,
            steps=steps,
        )
        for r in sw.results:
            s = r.random_summary(sw.suite)
            sweep[r.name].append(
                {
                    "obstacles": count,
                    "alive_end": s["alive_end"],
                    "mean_leader_distance": s["mean_leader_distance"],
                    "paired_vs_baseline": sw.paired_vs_baseline(r.name),
                }
            )
    out["sweep"] = {"counts": list(counts), "policies": sweep}

    # 7. survivors against leader distance; the best model on a path nobody trained or chose on
    names = [p["name"] for p in out["test"]["policies"]]
    front = pareto.pareto_front(pareto.points_of(out["test"], names))
    at_1500 = next((r for r in sweep[overall] if r["obstacles"] == 1500), None)
    path = pareto.fresh_path()
    log(f"fresh path {path.name!r}: {overall}, formation, {best_boids} x {args.sweep_scenes} scenes")
    fresh = evaluate(
        [(overall, by_name[overall]), rules[0], (best_boids, by_name[best_boids])],
        Suite(name="test", paths=(path,), obstacles=750, scenes=args.sweep_scenes, reference=False),
        baseline=best_boids,
        steps=steps,
    )
    out["pareto"] = {
        "sweep": [n for n, _ in sweep_policies],
        "sweep_of": "boids option 2 with its separation weight times "
        + ", ".join(f"{x:g}" for x in pareto.SEPARATION_SCALES),
        "boids": [n for n, _ in boids],
        "rules": [n for n, _ in rules],
        "models": list(models),
        "front": front,
        "target": pareto.verdicts(_policy(out, overall), at_1500),
        "issue_31": pareto.against_formation(out["test"], {n: out["models"][n]["approach"] for n in models}),
        "fresh_path": {
            "name": path.name,
            "description": path.description,
            "steps": len(path),
            "policies": {
                r.name: {**r.random_summary(fresh.suite), "paired_vs_baseline": fresh.paired_vs_baseline(r.name)}
                for r in fresh.results
            },
        },
    }

    # 4. the paper's figures: one reference run each (update time timed per chunk)
    log("reference runs for the figures")
    env = FlockEnv(Scene.reference(750), "test")
    series = {}
    for n in chosen:
        run = env.rollout(by_name[n], steps=steps, key=jax.random.PRNGKey(0))
        series[n] = series_dict(run, 250)
    out["figure_series_names"] = chosen

    # 5. PyBullet, one process per model
    out["pybullet"] = {}
    if not args.no_replay:
        for name in models:
            log(f"PyBullet replay of {name}")
            out["pybullet"][name] = replay(name, args.replay_steps)
    out["seconds"] = time.perf_counter() - t_all
    return out, series


def _progress():
    last = {}

    def cb(name, done, total, seconds):
        if done >= total and last.get(name) != done:
            last[name] = done
            log(f"  {name}: {total} steps in {seconds:.0f} s")

    return cb


def replay(name: str, steps: int | None) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            "-m",
            "jaxflock",
            "replay",
            "--policy",
            name,
            "--resync",
            "100",
            "--quiet",
            "--out",
            os.path.join(tmp, "r"),
        ]
        if steps:
            cmd += ["--steps", str(steps)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        report_file = os.path.join(tmp, "r", "parity_report.json")
        if not os.path.exists(report_file):
            return {"error": (proc.stderr or proc.stdout).strip().splitlines()[-1:], "agree": False}
        rep = json.load(open(report_file))
    return {
        "agree": bool(rep.get("agree")),
        "windows": rep.get("windows"),
        "windows_agree": rep.get("windows_agree"),
        "steps": rep.get("steps"),
        "max_window_position_error": rep.get("max_window_position_error"),
        "events": rep.get("events"),
        "seconds": time.perf_counter() - t0,
    }


# ===================================================================== figures
def make_figures(res: dict, series: dict, fig_dir: str):
    import csv

    import numpy as np

    from jaxflock.viz import plot_obstacle_sweep, plot_paper_panels, plot_training_grid

    os.makedirs(fig_dir, exist_ok=True)
    if res.get("pareto"):
        pareto.make_figure(res, os.path.join(fig_dir, "pareto.png"))
    sw = res["sweep"]
    plot_obstacle_sweep(
        sw["counts"],
        {n: [r["alive_end"] for r in rows] for n, rows in sw["policies"].items()},
        os.path.join(fig_dir, "survivors_vs_obstacles.png"),
        f"Drones alive at the end vs obstacles (path test, random-{res['sweep_scenes']}, 95 % CI)",
        "drones alive (of 30)",
        ylim=(0, 31),
    )
    plot_obstacle_sweep(
        sw["counts"],
        {n: [r["mean_leader_distance"] for r in rows] for n, rows in sw["policies"].items()},
        os.path.join(fig_dir, "leader_distance_vs_obstacles.png"),
        f"Mean leader distance vs obstacles (path test, random-{res['sweep_scenes']}, 95 % CI)",
        "units",
    )
    plot_paper_panels(
        {n: series[n] for n in res["figure_series_names"]},
        30,
        os.path.join(fig_dir, "paper_figures_4_7.png"),
        "Reference test scene (750 obstacles): best boids option and the best model of each approach",
    )
    curves = {}
    for name, m in res["models"].items():
        f = os.path.join(HERE, "results", f"{name}_metrics.csv")
        if not os.path.exists(f):
            continue
        with open(f) as fh:
            rows = list(csv.DictReader(fh))
        if not rows:
            continue
        x = np.array([float(r["drone_steps"]) for r in rows])
        curves.setdefault(m["approach"], {})[m["set"]] = (
            x,
            np.array([float(r["mean_reward"]) for r in rows]),
            np.array([float(r["alive_fraction"]) for r in rows]),
        )
    if curves:
        plot_training_grid(
            curves,
            os.path.join(fig_dir, "learning_curves.png"),
            "Learning curves (mean reward per member step; alive fraction dashed), seed 0",
        )
    seeds_file = os.path.join(HERE, "results", "seeds", "metrics.csv")
    if os.path.exists(seeds_file):
        from jaxflock.viz import plot_seed_curves

        with open(seeds_file) as fh:
            rows = list(csv.DictReader(fh))
        seeds = sorted({k.rsplit("_seed", 1)[1] for k in rows[0] if k.startswith("mean_reward_seed")}, key=int)
        x = np.array([float(r["drone_steps"]) for r in rows])
        reward = np.array([[float(r[f"mean_reward_seed{s}"]) for s in seeds] for r in rows])
        alive = np.array([[float(r[f"alive_fraction_seed{s}"]) for s in seeds] for r in rows])
        meta = json.load(open(os.path.join(HERE, "results", "seeds", "about.json")))
        plot_seed_curves(
            x,
            reward,
            alive,
            os.path.join(fig_dir, "learning_curve_seeds.png"),
            f"{meta['experiment']}: {len(seeds)} seeds, mean and spread",
        )


# ======================================================================== page
def _ci(c: dict | None, digits: int = 1) -> str:
    if not c or c.get("mean") is None:
        return "-"
    if c.get("ci_low") is None:
        return f"{c['mean']:.{digits}f}"
    return f"{c['mean']:.{digits}f} [{c['ci_low']:.{digits}f}, {c['ci_high']:.{digits}f}]"


def _verdict(c: dict | None, better_high: bool) -> str:
    if not c or c.get("ci_low") is None:
        return "n/a"
    if c["ci_low"] > 0:
        return "beats" if better_high else "loses"
    if c["ci_high"] < 0:
        return "loses" if better_high else "beats"
    return "ties"


def _policy(res: dict, name: str) -> dict:
    return next(p for p in res["test"]["policies"] if p["name"] == name)


def _parity_cell(res: dict, name: str) -> str:
    rep = res["pybullet"].get(name)
    if not rep:
        return "not run"
    if rep.get("error"):
        return "failed: " + " ".join(rep["error"])
    word = "agree" if rep["agree"] else "DISAGREE"
    return (
        f"{word}: {rep['windows_agree']}/{rep['windows']} windows ({rep['steps']} steps), "
        f"max error {rep['max_window_position_error']:.1e}"
    )


def write_page(res: dict, path: str, fig_rel: str):
    best_boids = res["best_boids"]
    k = res["scenes"]
    lines = [
        "# Results: boids and the learned approaches",
        "",
        "Generated by `python experiments/make_results.py` from the shipped models (`jaxflock/data/models`,",
        "trained by `python experiments/train_all.py` from `experiments/<name>.toml`); do not edit by hand.",
        f"Machine: {res['machine'].get('cpu', '?')}, {res['machine'].get('cores', '?')} cores; generation took "
        f"{res['seconds'] / 60:.0f} min."
        + (f" Episodes cut at {res['steps_limit']} steps." if res["steps_limit"] else ""),
        "",
        "How to read it: every cell is `reference` (the paper's scene: its starts and 750 obstacles on path",
        f"`test`) and the mean over random-{k} with its 95 % Student t interval (SPEC 6.1; scene k from",
        "`PRNGKey(10000 + k)`). Paired differences are per-scene differences on the same random scenes;",
        '"beats" means the interval lies above zero on the good side (more survivors, smaller leader',
        'distance), "loses" on the bad side, "ties" otherwise.',
        "",
        "Model selection never looked at the test suite: each model is the policy after one of the equal",
        "segments of its training (listed at the end; central, trained by brax in one go, has one), chosen",
        "on the validation suite (16 random fields on the three training paths,",
        "`PRNGKey(20000 + k)`) by the score *mean survivors - max(0, mean leader distance - 8)*, a tie to the closer; the best",
        "boids option and the best model of each approach were chosen by the same score on the same suite.",
        f"The test suite ran once, for the final table. Best boids option by that rule: **{best_boids}**"
        + (
            f" (most survivors on validation: {res['most_surviving_boids']}, compared below too)."
            if res["most_surviving_boids"] != best_boids
            else "."
        ),
        "",
    ]
    # headline
    best = res["best_model"]
    bp = _policy(res, best)
    ref = bp["reference"]
    paired = bp["paired_vs_baseline"]
    beats = paired and paired["alive_end"]["ci_low"] is not None and paired["alive_end"]["ci_low"] > 0
    lines += [
        "## Headline",
        "",
        f"Best learned model (validation score): **{best}**. Reference test scene: {ref['alive_end']} of 30 alive "
        f"at a mean leader distance of {ref['mean_leader_distance']:.2f}. Random-{k}: "
        f"{_ci(bp['random']['alive_end'])} alive, leader distance {_ci(bp['random']['mean_leader_distance'], 2)}; "
        f"paired against {best_boids}: survivors {_ci(paired['alive_end'])} (**{'above zero' if beats else 'not above zero'}**), "
        f"leader distance {_ci(paired['mean_leader_distance'], 2)}.",
        "",
    ]
    if res.get("pareto"):
        pr = res["pareto"]
        target = pr["target"]
        missed = [c for c, ok in target["checks"].items() if not ok]
        t = pareto.TARGET
        learned = [n for n in pr["front"] if n in pr["models"]]
        lines += [
            f"Issue 23's target (at least {t['reference_alive']} of 30 alive within a mean leader distance of "
            f"{t['distance']:g} on the reference scene, at least {t['random_alive']} within {t['distance']:g} on "
            f"random-{k}, both paired "
            f"intervals on the good side of {best_boids}, at least {t['alive_1500']} alive at 1500 obstacles): "
            + (f"**met** by {best}." if target["met"] else f"**not met** by {best} ({'; '.join(missed)})."),
            "",
            "On the Pareto front of survivors against leader distance (random means): "
            + ", ".join(f"`{n}`" for n in pr["front"])
            + (
                f"; learned models on it: {', '.join(f'`{n}`' for n in learned)}." if learned else "; no learned model."
            ),
            "",
        ]
    # Table 2
    lines += [
        "## Boids options (paper Table 2)",
        "",
        "| option | alive, reference | alive, random | paper alive | leader distance, reference | "
        "leader distance, random | paper distance | validation score |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for n in ("boids:1", "boids:2", "boids:3", "boids:4"):
        p = _policy(res, n)
        paper = p.get("paper_table2") or {}
        lines.append(
            f"| {n}{' (best)' if n == best_boids else ''} | {p['reference']['alive_end']} | "
            f"{_ci(p['random']['alive_end'])} | {paper.get('alive_end', '-')} | "
            f"{p['reference']['mean_leader_distance']:.2f} | {_ci(p['random']['mean_leader_distance'], 2)} | "
            f"{paper.get('mean_leader_distance', '-')} | {res['boids_validation'][n]['score']:.2f} |"
        )
    lines += [
        "",
        "These are SPEC 3's rules; the paper's code had others (one-sided box contacts, a sequential "
        "update, the leader exposed). Table 2 under both rule sets, the gap decomposed switch by switch, "
        "and the shipped models under the paper's rules: [rules.md](rules.md#results) "
        "(`python experiments/paper_rules.py`).",
        "",
    ]
    # one table per approach
    for approach, title in APPROACH_TITLES.items():
        names = [n for n, m in res["models"].items() if m["approach"] == approach]
        if not names:
            continue
        lines += [
            f"## {title}",
            "",
            "| model | alive, reference | alive, random | paper alive | leader distance, reference | "
            "leader distance, random | paper distance | survivors vs " + best_boids + ", paired | "
            "leader distance vs " + best_boids + ", paired | PyBullet (reference scene, windows of 100) | "
            "trained (drone-steps, chosen / total; time) | validation score |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for n in names:
            p, m = _policy(res, n), res["models"][n]
            pv = p["paired_vs_baseline"]
            paper = PAPER.get(approach, {}).get(m["set"])
            total = max((c["drone_steps"] for c in m.get("candidates") or []), default=m["drone_steps"])
            secs = m.get("train_seconds")
            lines.append(
                f"| {n}{' (best)' if res['best_per_approach'].get(approach) == n else ''} | "
                f"{p['reference']['alive_end']} | {_ci(p['random']['alive_end'])} | {paper[0] if paper else '-'} | "
                f"{p['reference']['mean_leader_distance']:.2f} | {_ci(p['random']['mean_leader_distance'], 2)} | "
                f"{paper[1] if paper else '-'} | {_ci(pv['alive_end'])} **{_verdict(pv['alive_end'], True)}** | "
                f"{_ci(pv['mean_leader_distance'], 2)} **{_verdict(pv['mean_leader_distance'], False)}** | "
                f"{_parity_cell(res, n)} | {m['drone_steps']:,} / {total:,}; "
                f"{'-' if secs is None else f'{secs / 60:.1f} min'} | "
                f"{(m['validation'] or {}).get('score', float('nan')):.2f} |"
            )
        lines.append("")
    if res.get("paired_vs_most_surviving_boids"):
        ms = res["most_surviving_boids"]
        lines += [
            f"## Against {ms} (the boids option with most survivors on validation)",
            "",
            f"| model | survivors vs {ms}, paired | leader distance vs {ms}, paired |",
            "|---|---|---|",
        ]
        for n, d in res["paired_vs_most_surviving_boids"].items():
            if n.startswith("boids"):
                continue
            lines.append(
                f"| {n} | {_ci(d['alive_end'])} **{_verdict(d['alive_end'], True)}** | "
                f"{_ci(d['mean_leader_distance'], 2)} **{_verdict(d['mean_leader_distance'], False)}** |"
            )
        lines.append("")
    if res.get("pareto"):
        lines += _pareto_section(res, fig_rel)
    # sweep
    sw = res["sweep"]
    lines += [
        f"## Survivors against obstacle count (path test, random-{res['sweep_scenes']}, keys `PRNGKey(10000 + k)`)",
        "",
        "| policy | " + " | ".join(str(c) for c in sw["counts"]) + " |",
        "|---|" + "---|" * len(sw["counts"]),
    ]
    for n, rows in sw["policies"].items():
        lines.append(f"| {n} | " + " | ".join(_ci(r["alive_end"]) for r in rows) + " |")
    lines += [
        "",
        f"![survivors against obstacles]({fig_rel}/survivors_vs_obstacles.png)",
        f"![leader distance against obstacles]({fig_rel}/leader_distance_vs_obstacles.png)",
        "",
        "## The paper's Figures 4-7 (reference test scene)",
        "",
        "Alive / collided per step, per-drone update time (Gaussian filter, sigma = 20) and mean leader",
        "distance, for the best boids option and the best model of each approach:",
        "",
        f"![Figures 4-7]({fig_rel}/paper_figures_4_7.png)",
        "",
        "## Learning curves",
        "",
        f"![learning curves]({fig_rel}/learning_curves.png)",
        "",
    ]
    if os.path.exists(os.path.join(os.path.dirname(path), fig_rel, "learning_curve_seeds.png")):
        lines += [f"![learning curves of several seeds]({fig_rel}/learning_curve_seeds.png)", ""]
    if res["pybullet"]:
        steps = sorted({r.get("steps") for r in res["pybullet"].values() if r.get("steps")})
        lines += [
            "PyBullet column: `jaxflock replay --policy NAME --resync 100"
            + (f" --steps {steps[-1]}`" if steps else "`")
            + " on the reference test scene (JAX float64; PyBullet restarted from the JAX state every 100 "
            "steps; a window agrees when both remove the same drones at the same steps and every position "
            "stays within 1e-6, SPEC 6.2).",
            "",
        ]
    lines += [
        "## Candidates on the validation suite",
        "",
        "| model | " + " | ".join(["candidate (drone-steps): alive, leader distance, score"]) + " |",
        "|---|---|",
    ]
    for n, m in res["models"].items():
        cells = "; ".join(
            f"{c['drone_steps']:,}: {c['alive_end']['mean']:.1f}, "
            f"{c['mean_leader_distance']['mean']:.1f}, {c['score']:.1f}"
            for c in m.get("candidates") or []
        )
        lines.append(f"| {n} | {cells or '-'} |")
    lines += _seeds_section()
    lines += ["", "What was tried, and what happened: [experiments/NOTES.md](../experiments/NOTES.md).", ""]
    with open(path, "w") as fh:
        fh.write("\n".join(lines))


def _seeds_section(records: str = os.path.join(HERE, "results")) -> list[str]:
    """The spread over seeds of every recipe run by ``experiments/seeds.py``."""
    import glob

    files = sorted(glob.glob(os.path.join(records, "*_seeds.json")))
    if not files:
        return []
    lines = [
        "",
        "## Seeds: the spread of a recipe",
        "",
        "Each recipe trained again with only its seed changed, chosen on validation as the shipped model was "
        "(`python experiments/seeds.py NAME`; `experiments/results/NAME_seeds.json`). Per seed: alive, leader distance.",
        "",
        "| recipe | seed | validation (random-16) | test, reference | test, random-32 |",
        "|---|---|---|---|---|",
    ]
    for file in files:
        with open(file) as fh:
            rec = json.load(fh)
        for row in rec["seeds"]:
            note = " (shipped)" if row.get("shipped_model") else ""
            if row.get("reproduces_shipped_model_bit_for_bit"):
                note = " (retrained: the shipped model, bit for bit)"
            cells = [
                f"{row[w]['alive_end']:.1f} at {row[w]['mean_leader_distance']:.2f}"
                for w in ("validation", "test_reference", "test_random")
            ]
            lines.append(f"| {rec['experiment']} | {row['seed']}{note} | " + " | ".join(cells) + " |")
        sp = rec["spread"]
        cells = [
            f"{sp[w + '.alive_end']['min']:.1f}-{sp[w + '.alive_end']['max']:.1f} at "
            f"{sp[w + '.mean_leader_distance']['min']:.2f}-{sp[w + '.mean_leader_distance']['max']:.2f}"
            for w in ("validation", "test_reference", "test_random")
        ]
        lines.append(f"| {rec['experiment']} | range of {len(rec['seeds'])} | " + " | ".join(cells) + " |")
    return lines


def _pareto_section(res: dict, fig_rel: str) -> list[str]:
    pr = res["pareto"]
    fp = pr["fresh_path"]
    lines = [
        "## Survivors against leader distance",
        "",
        f"![survivors against leader distance]({fig_rel}/pareto.png)",
        "",
        f"Every policy of the test suite above (random-{res['scenes']} means, 95 % intervals both ways). Grey: "
        f"{pr['sweep_of']}, the trade-off fixed weights can buy. Blue: the paper's options. Green: the formation "
        "rule (`jaxflock.task.formation`, hand-set gains, nothing learned; [formation.md](formation.md)). Orange: the "
        "shipped models; red star: the best by validation score. The shaded band is a leader distance of at most 8.",
        "",
        "| condition of issue 23 for " + res["best_model"] + " | met |",
        "|---|---|",
    ]
    lines += [f"| {c} | {'yes' if ok else '**no**'} |" for c, ok in pr["target"]["checks"].items()]
    if pr.get("issue_31"):
        t = pareto.TARGET_31
        i31 = pr["issue_31"]
        lines += [
            "",
            f"Against the formation rule, paired on random-{res['scenes']} (issue 31). *Learning alone*: an "
            f"approach without a hand rule (not {', '.join(pareto.WITH_A_RULE)}) keeping at least "
            f"{t['reference_alive']} of 30 on the reference scene and at least {t['random_alive']} on random-"
            f"{res['scenes']} within a mean leader distance of {t['distance']:g}. *Beside formation*: the survivors' "
            f"interval's low end at least {t['survivors_low_end']:g} and the leader-distance interval wholly below 0. "
            "Met by: learning alone "
            + (", ".join(f"`{n}`" for n in i31["learning_alone"]) or "**none**")
            + "; beside formation "
            + (", ".join(f"`{n}`" for n in i31["pareto_vs_formation"]) or "**none**")
            + ".",
            "",
            "| model | alive, reference | alive, random | leader distance, random | survivors vs formation | "
            "distance vs formation | learning alone | beside formation |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for n, r in i31["rows"].items():
            p, pv = _policy(res, n), r["paired_vs_formation"]
            lines.append(
                f"| {n} | {p['reference']['alive_end']} | {_ci(p['random']['alive_end'])} | "
                f"{_ci(p['random']['mean_leader_distance'], 2)} | {_ci(pv['alive_end'])} | "
                f"{_ci(pv['mean_leader_distance'], 2)} | {'yes' if r['learning_alone'] else 'no'} | "
                f"{'yes' if r['beside_formation'] else 'no'} |"
            )
    lines += ["", "| policy | alive, random | leader distance, random |", "|---|---|---|"]
    for n in pr["sweep"] + pr["rules"]:
        p = _policy(res, n)
        lines.append(f"| {n} | {_ci(p['random']['alive_end'])} | {_ci(p['random']['mean_leader_distance'], 2)} |")
    lines += [
        "",
        f"A path no model was trained or selected on: `{fp['name']}` ({fp['steps']} steps, {fp['description']}; "
        f"made by the autopilot in `experiments/pareto.py`), 750 obstacles, random-{res['sweep_scenes']}:",
        "",
        "| policy | alive | leader distance |",
        "|---|---|---|",
    ]
    for n, v in fp["policies"].items():
        lines.append(f"| {n} | {_ci(v['alive_end'])} | {_ci(v['mean_leader_distance'], 2)} |")
    return lines + [""]


def main(argv=None) -> int:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", type=int, default=32, help="random scenes of the test suite (default 32)")
    p.add_argument("--validation-scenes", type=int, default=16, help="scenes to choose the best boids option")
    p.add_argument("--sweep-scenes", type=int, default=8, help="random scenes per obstacle count (default 8)")
    p.add_argument("--steps", type=int, default=None, help="cut every episode at this many steps")
    p.add_argument(
        "--replay-steps", type=int, default=2000, help="PyBullet steps per model (default 2000; 0 = the whole episode)"
    )
    p.add_argument("--no-replay", action="store_true", help="skip PyBullet")
    p.add_argument("--quick", action="store_true", help="smoke run: 2 scenes, 300 steps, no PyBullet, to a temp dir")
    p.add_argument("--records", default=os.path.join(HERE, "results"))
    p.add_argument("--page", default=os.path.join(ROOT, "docs", "results.md"))
    p.add_argument("--page-only", action="store_true", help="rewrite the page from results.json")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.quick:
        args.scenes, args.validation_scenes, args.sweep_scenes, args.steps = 2, 2, 2, args.steps or 300
        args.no_replay = True
        if args.page == os.path.join(ROOT, "docs", "results.md"):
            args.page = os.path.join(tempfile.mkdtemp(prefix="jaxflock-results-"), "results.md")
    fig_rel = "results"
    fig_dir = os.path.join(os.path.dirname(args.page), fig_rel)
    data_file = os.path.join(fig_dir, "results.json")
    if args.page_only:
        res = json.load(open(data_file))
        if res.get("pareto"):  # drawn from results.json alone
            pareto.make_figure(res, os.path.join(fig_dir, "pareto.png"))
    else:
        from jaxflock.runtime import enable_compilation_cache

        enable_compilation_cache()
        res, series = run_all(args)
        os.makedirs(fig_dir, exist_ok=True)
        make_figures(res, series, fig_dir)
        with open(data_file, "w") as fh:
            json.dump(res, fh, indent=1)
    write_page(res, args.page, fig_rel)
    log(f"wrote {args.page} and {fig_dir}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
