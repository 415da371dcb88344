"""``jaxflock simulate``: whole episodes, the paper's numbers, series and plots."""

from __future__ import annotations

import json
import os
import sys
import time
import warnings

import jax
import numpy as np

from ..outputs import staged_output
from ..results.evaluation import PAPER_TABLE2, describe_rules, paper_note
from ..results.summary import series_dict, summarise
from ..runtime import machine_info, progress_printer
from ..sim.paths import LeaderPath
from ..task.env import FlockEnv
from ..viz import plot_series
from .args import rules_of
from .common import (
    REMOVAL_KINDS,
    build_scenes,
    check_result_dir,
    fmt,
    print_rules_note,
    resolve_policy,
    step_kernel_that_runs,
)

SIMULATE_FILES = ("summary.json", "series.json", "alive.png", "update_time.png", "leader_distance.png")


def run(args) -> int:
    check_result_dir(args.out, SIMULATE_FILES)
    args.step_kernel = step_kernel_that_runs(args)
    path = LeaderPath.load(args.path)
    policy, label = resolve_policy(args)
    scenes, layout = build_scenes(args, path)
    rules = rules_of(args)
    env = FlockEnv(scenes if args.envs > 1 else scenes[0], path, step_kernel=args.step_kernel, rules=rules)
    progress = None if args.quiet else progress_printer()
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # empty means on steps without members are expected
        rollout = env.rollout(
            policy, steps=args.steps, key=jax.random.PRNGKey(args.seed), chunk=args.chunk, progress=progress
        )
        per_env = rollout.per_env()
        series = series_dict(rollout, rollout.chunk)
    base = {
        "approach": args.approach,
        "policy": label,
        "weights": [round(float(w), 6) for w in np.asarray(policy.weights)] if args.approach == "boids" else None,
        "policy_dir": args.policy,
        "n_drones": env.n_drones,
        "obstacles": args.obstacles,
        "obstacles_kept": [s.n_obstacles for s in scenes],
        "path": path.name,
        "path_steps": len(path),
        "envs": args.envs,
        "layout": layout,
        "seed": args.seed,
        "step_kernel": args.step_kernel,
        "rules": rules.as_dict(),
        "wall_seconds": time.perf_counter() - t0,
        "machine": machine_info(),
    }
    summary = summarise(per_env, base)
    with staged_output(args.out) as tmp:
        with open(os.path.join(tmp, "summary.json"), "w") as fh:
            json.dump(summary, fh, indent=1)
        with open(os.path.join(tmp, "series.json"), "w") as fh:
            json.dump(series, fh)
        if not args.no_plots:
            plot_series(series, tmp, env.n_drones, label)
    option = args.option if args.option is not None else (4 if args.weights is None else None)
    paper = PAPER_TABLE2.get(option) if args.approach == "boids" and args.drones == 30 else None
    print_table(summary, paper)
    print(f"rules: {rules.name} ({describe_rules(rules)})")
    if args.policy is not None:
        print_rules_note(args.policy, rules)
    if summary["leader_removed"]:
        print(
            f"the leader was removed in {summary['leader_removed']} of {args.envs} episode(s), which ended there "
            "(under these rules a member's box can remove it; SPEC 7)"
        )
    if paper is not None:
        print(paper_note(rules))
    if args.envs == 1:
        print("one scene is one draw of a chaotic flock: `jaxflock evaluate` gives means with 95 % intervals")
    print(f"wrote {args.out}/summary.json, series.json" + ("" if args.no_plots else " and 3 plots"))
    return 0


def print_table(summary: dict, paper: tuple | None, stream=None):
    stream = stream or sys.stdout
    n = summary["n_drones"]
    whole = 0 if summary["envs"] == 1 else 1
    rows = [
        (
            "drones alive at end",
            f"{fmt(summary['alive_end'], summary.get('alive_end_std'), whole)} / {n}",
            f"{paper[0]} / 30" if paper else "",
        ),
        (
            "update time per drone (ms)",
            fmt(summary["update_ms"], summary.get("update_ms_std"), 5),
            f"{paper[1]:.2f}" if paper else "",
        ),
        (
            "mean leader distance",
            fmt(summary["mean_leader_distance"], summary.get("mean_leader_distance_std")),
            f"{paper[2]:.2f}" if paper else "",
        ),
        ("steps", fmt(summary["steps"], summary.get("steps_std"), 0), ""),
        (
            "collisions floor/obstacle/drone",
            "/".join(fmt(summary["collisions"][k], None, whole) for k in REMOVAL_KINDS),
            "",
        ),
    ]
    head = (
        f"{summary['policy']} | path {summary['path']} | {summary['obstacles']} obstacles | "
        f"{n} drones | {summary['envs']} env(s), {summary['layout']} layout"
    )
    w0 = max(len(r[0]) for r in rows)
    w1 = max(max(len(r[1]) for r in rows), len("jaxflock"))
    print(head, file=stream)
    print(f"{'':<{w0}}  {'jaxflock':>{w1}}  {'paper (Table 2)' if paper else ''}", file=stream)
    for a, b, c in rows:
        print(f"{a:<{w0}}  {b:>{w1}}  {c}", file=stream)
