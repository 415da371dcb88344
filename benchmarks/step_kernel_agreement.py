"""Does the CPU step kernel fly like the XLA step in distribution?

Its sums are in partner order and XLA's are reassociated, so a long episode
with it is another draw of the chaotic flock, not the same trajectory. This
script evaluates policies on the test suite (the reference layout and
random-32, the full path) once with ``JAXFLOCK_STEP_KERNEL=1`` and once
without, each in its own process (the flag is the default of every FlockEnv),
and reports per policy and metric the paired difference kernel - default on
the same scenes with its 95 % Student t interval (SPEC 6.1's paired
comparison), and how many scenes came out identical.

    python benchmarks/step_kernel_agreement.py                 # boids:4 and vector2_small
    python benchmarks/step_kernel_agreement.py --smoke         # 2 scenes, 200 steps

Writes benchmarks/results/step_kernel_agreement.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile

import numpy as np

from jaxflock.outputs import write_json

HERE = os.path.dirname(os.path.abspath(__file__))
METRICS = ("alive_end", "mean_leader_distance")


def evaluate(policies, kernel: bool, out: str, extra: list[str]) -> dict:
    env = dict(os.environ, JAXFLOCK_STEP_KERNEL="1" if kernel else "0")
    cmd = [sys.executable, "-m", "jaxflock", "evaluate", *policies, "--out", out, "--no-plots", "--quiet", *extra]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode:
        raise SystemExit(f"step_kernel_agreement: {' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    with open(os.path.join(out, "evaluation.json")) as fh:
        return json.load(fh)


def paired(default: list[float], kernel: list[float]) -> dict:
    from scipy import stats

    d = np.asarray(kernel, float) - np.asarray(default, float)
    n = len(d)
    half = float(stats.t.ppf(0.975, n - 1) * d.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    return {"mean": float(d.mean()), "ci95": [float(d.mean() - half), float(d.mean() + half)],
            "identical_scenes": int(np.sum(d == 0)), "scenes": n,
            "interval_contains_zero": bool(d.mean() - half <= 0 <= d.mean() + half)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("policies", nargs="*", default=["boids:4", "vector2_small"])
    parser.add_argument("--smoke", action="store_true", help="2 scenes, 200 steps: checks that the script works")
    parser.add_argument("--out", default=os.path.join(HERE, "results", "step_kernel_agreement.json"))
    args = parser.parse_args(argv)
    from jaxflock import step_kernel

    if not step_kernel.available():
        raise SystemExit("step_kernel_agreement: the CPU step kernel does not build here")
    extra = ["--scenes", "2", "--steps", "200"] if args.smoke else []
    with tempfile.TemporaryDirectory() as tmp:
        runs = {k: evaluate(args.policies, k == "kernel", os.path.join(tmp, k), extra) for k in ("default", "kernel")}
    result = {"benchmark": "step_kernel_agreement", "suite": runs["default"]["suite"],
              "machine": runs["default"]["machine"], "policies": []}
    for mine, theirs in zip(runs["default"]["policies"], runs["kernel"]["policies"]):
        row = {"policy": mine["name"]}
        for metric in METRICS:
            # the random scenes only: the reference scene is one more draw, shown on its own
            a = [s[metric] for s in mine["per_scene"] if s["scene"] != "reference"]
            b = [s[metric] for s in theirs["per_scene"] if s["scene"] != "reference"]
            row[metric] = {"default_mean": float(np.mean(a)), "kernel_mean": float(np.mean(b)),
                           "kernel_minus_default": paired(a, b),
                           "reference_scene": [mine["reference"][metric], theirs["reference"][metric]]}
            diff = row[metric]["kernel_minus_default"]
            print(f"{mine['name']:16s} {metric:22s} default {np.mean(a):7.2f}  kernel {np.mean(b):7.2f}  "
                  f"paired {diff['mean']:+.2f} [{diff['ci95'][0]:+.2f}, {diff['ci95'][1]:+.2f}]  "
                  f"identical {diff['identical_scenes']}/{diff['scenes']}")
        result["policies"].append(row)
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
