"""``jaxflock evaluate``: policies on an evaluation suite, with 95 % intervals (SPEC 6.1)."""

from __future__ import annotations

import json
import os
import time

from ..outputs import staged_output
from ..results import evaluation
from ..results.evaluation_plots import plot_evaluation
from ..runtime import machine_info, progress_printer
from .args import rules_of
from .common import check_result_dir, check_suite, print_rules_note, step_kernel_that_runs

EVALUATE_FILES = ("evaluation.json", "survivors.png", "leader_distance.png", "survivors_per_scene.png")


def run(args) -> int:
    check_result_dir(args.out, EVALUATE_FILES)
    args.step_kernel = step_kernel_that_runs(args)
    names = list(dict.fromkeys(args.policies))  # a policy named twice runs once
    if args.baseline is not None and args.baseline not in names:
        names.insert(0, args.baseline)
    policies = [(name, evaluation.parse_policy(name)) for name in names]
    suite = evaluation.Suite.named(
        args.suite, path=args.path, obstacles=args.obstacles, scenes=args.scenes, n_drones=args.drones
    )
    check_suite(suite, args)
    printers: dict = {}

    def progress(name, done, total, seconds):
        printers.setdefault(name, progress_printer(f"{name}: "))(done, total, seconds)

    t0 = time.perf_counter()
    ev = evaluation.evaluate(
        policies,
        suite,
        baseline=args.baseline,
        steps=args.steps,
        seed=args.seed,
        progress=None if args.quiet else progress,
        step_kernel=args.step_kernel,
        rules=rules_of(args),
    )
    result = ev.to_json()
    result.update({"wall_seconds": time.perf_counter() - t0, "steps_limit": args.steps, "machine": machine_info()})
    with staged_output(args.out) as tmp:
        with open(os.path.join(tmp, "evaluation.json"), "w") as fh:
            json.dump(result, fh, indent=1)
        if not args.no_plots:
            plot_evaluation(ev, tmp)
    print(ev.table())
    for name in names:
        print_rules_note(name, ev.rules)
    print(
        f"wrote {args.out}/evaluation.json"
        + ("" if args.no_plots else ", survivors.png, leader_distance.png, survivors_per_scene.png")
    )
    return 0
