"""Does the CPU step kernel fly like the XLA step in distribution?

Its sums are in partner order and XLA's are reassociated, so a long episode
with it is another draw of the chaotic flock, not the same trajectory. This
script evaluates policies on the test suite (the reference layout and
random-32, the full path) once with the step kernel (``jaxflock evaluate
--step-kernel``) and once without, in one process, and reports per policy and
metric the paired difference kernel - default on the same scenes with its
95 % Student t interval (SPEC 6.1's paired comparison), and how many scenes
came out identical. It also records whether the kernel's custom call is in
the compiled step of the kernel runs (so a silent fallback cannot pass for
agreement).

    python benchmarks/step_kernel_agreement.py                 # boids:4 and vector2_small
    python benchmarks/step_kernel_agreement.py --smoke         # 2 scenes, 200 steps
    python benchmarks/step_kernel_agreement.py --rules paper boids:1 boids:2 boids:3 boids:4   # the sequential kernel

Writes benchmarks/results/step_kernel_agreement.json (``--rules R``: ..._R.json).
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

from jaxflock.outputs import write_json
from jaxflock.runtime import machine_info

HERE = os.path.dirname(os.path.abspath(__file__))
METRICS = ("alive_end", "mean_leader_distance")


def evaluate(policies, kernel: bool, scenes: int, steps: int | None, rules) -> dict:
    """``jaxflock evaluate`` of ``policies`` on the test suite, in this process."""
    from jaxflock.results import evaluation

    suite = evaluation.Suite.named("test", scenes=scenes)
    parsed = [(name, evaluation.parse_policy(name)) for name in policies]
    return evaluation.evaluate(parsed, suite, steps=steps, step_kernel=kernel, rules=rules).to_json()


def kernel_in_program(policy_name: str, rules) -> bool:
    """Whether the kernel's custom call (the step kernel's, or under a sequential
    update the sequential kernel's) is in a kernel run's compiled step."""
    import jax

    import jaxflock
    from jaxflock.native import sequential_kernel, step_kernel
    from jaxflock.results import evaluation

    env = jaxflock.FlockEnv(jaxflock.Scene.reference(750), "test", num_envs=2, step_kernel=True, rules=rules)
    state, policy = env.reset(), evaluation.parse_policy(policy_name)
    text = env._chunk_fn(2).lower(env.params, state, policy, jax.random.PRNGKey(0), 2).compile().as_text()
    return (sequential_kernel.TARGET if rules.update == "sequential" else step_kernel.TARGET) in text


def paired(default: list[float], kernel: list[float]) -> dict:
    from scipy import stats

    d = np.asarray(kernel, float) - np.asarray(default, float)
    n = len(d)
    half = float(stats.t.ppf(0.975, n - 1) * d.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    return {
        "mean": float(d.mean()),
        "ci95": [float(d.mean() - half), float(d.mean() + half)],
        "identical_scenes": int(np.sum(d == 0)),
        "scenes": n,
        "interval_contains_zero": bool(d.mean() - half <= 0 <= d.mean() + half),
    }


def compare(policies, scenes: int = 32, steps: int | None = None, rules=None) -> dict:
    """Both runs and their paired differences (the JSON this script writes)."""
    from jaxflock.sim.rules import DEFAULT

    rules = rules or DEFAULT
    runs = {k: evaluate(policies, k == "kernel", scenes, steps, rules) for k in ("default", "kernel")}
    result = {
        "benchmark": "step_kernel_agreement",
        "suite": runs["default"]["suite"],
        "steps_limit": steps,
        "machine": machine_info(),
        "step_kernel": {k: runs[k]["step_kernel"] for k in runs},
        "rules": rules.as_dict(),
        "kernel_in_program": {name: kernel_in_program(name, rules) for name in policies},
        "policies": [],
    }
    for mine, theirs in zip(runs["default"]["policies"], runs["kernel"]["policies"]):
        row = {"policy": mine["name"]}
        for metric in METRICS:
            # the random scenes only: the reference scene is one more draw, shown on its own
            a = [s[metric] for s in mine["per_scene"] if s["scene"] != "reference"]
            b = [s[metric] for s in theirs["per_scene"] if s["scene"] != "reference"]
            row[metric] = {
                "default_mean": float(np.mean(a)),
                "kernel_mean": float(np.mean(b)),
                "kernel_minus_default": paired(a, b),
                "reference_scene": [mine["reference"][metric], theirs["reference"][metric]],
            }
            diff = row[metric]["kernel_minus_default"]
            print(
                f"{mine['name']:16s} {metric:22s} default {np.mean(a):7.2f}  kernel {np.mean(b):7.2f}  "
                f"paired {diff['mean']:+.2f} [{diff['ci95'][0]:+.2f}, {diff['ci95'][1]:+.2f}]  "
                f"identical {diff['identical_scenes']}/{diff['scenes']}"
            )
        result["policies"].append(row)
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("policies", nargs="*", default=["boids:4", "vector2_small"])
    parser.add_argument("--smoke", action="store_true", help="2 scenes, 200 steps: checks that the script works")
    parser.add_argument("--rules", default="default", help="the rule set (default, paper, or field=value pairs)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    from jaxflock.native import sequential_kernel, step_kernel
    from jaxflock.sim.rules import Rules

    rules = Rules.parse(args.rules)
    suffix = "" if args.rules == "default" else "_" + args.rules.replace("=", "-").replace(",", "_")
    args.out = args.out or os.path.join(HERE, "results", f"step_kernel_agreement{suffix}.json")
    if not (step_kernel.available() and sequential_kernel.available()):
        raise SystemExit("step_kernel_agreement: the CPU kernels do not build here")
    result = compare(args.policies, *((2, 200) if args.smoke else (32, None)), rules=rules)
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
