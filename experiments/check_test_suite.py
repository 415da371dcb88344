"""Check that every shipped model and boids option still flies the test suite
exactly as the committed results say: each policy's per-scene results
(survivors, mean leader distance, steps, removals by kind, on the reference
scene and random-32, the whole path) against ``docs/results/results.json``,
bit for bit (the same machine kind: XLA's CPU code is deterministic there),
on every field the committed record holds.

    python experiments/check_test_suite.py                  # all 19 policies (about 3 minutes)
    python experiments/check_test_suite.py boids:2 vector1_small

Exits 1 and names the first differing scene of each policy that differs.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "docs", "results", "results.json")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("policies", nargs="*", help="policy names (default: every policy of results.json)")
    parser.add_argument("--results", default=RESULTS)
    args = parser.parse_args(argv)
    from jaxflock.results.evaluation import Suite, evaluate, parse_policy
    from jaxflock.runtime import enable_compilation_cache, quiet_cache_warnings
    from jaxflock.sim.rules import Rules

    quiet_cache_warnings()
    enable_compilation_cache()
    try:
        with open(args.results) as fh:
            committed = json.load(fh)
    except (OSError, ValueError) as err:
        raise SystemExit(f"check_test_suite: cannot read {args.results}: {err}") from None
    test = committed["test"]
    expected = {p["name"]: p["per_scene"] for p in test["policies"]}
    names = args.policies or list(expected)
    unknown = [n for n in names if n not in expected]
    if unknown:
        raise SystemExit(f"check_test_suite: {unknown} are not in {args.results}")
    # the rules the record ran under (one written before SPEC 3.3's amendment: obstacles-only avoidance)
    rules = Rules.from_record(test.get("rules"))
    suite = Suite.named("test", scenes=test["scenes"])
    if suite.describe() != test["suite"]:
        raise SystemExit(f"check_test_suite: the test suite changed: {suite.describe()} vs {test['suite']}")
    bad = 0
    for name in names:
        t0 = time.perf_counter()
        run = evaluate([(name, parse_policy(name))], suite, steps=committed["steps_limit"], rules=rules)
        rows = run.results[0].per_scene
        # the fields the committed record has (fields added since, like leader_removed, are not in it)
        got = [{k: r[k] for k in e if k in r} for r, e in zip(json.loads(json.dumps(rows)), expected[name])]
        same = len(rows) == len(expected[name]) and got == expected[name]
        first = next((i for i, (a, b) in enumerate(zip(got, expected[name])) if a != b), None)
        print(
            f"{name:16s} {len(got):3d} scenes  {'identical' if same else 'DIFFERS'}"
            + (
                ""
                if same
                else f" (first at scene {expected[name][first]['scene'] if first is not None else '?'}:"
                f" {got[first] if first is not None else ''} vs "
                f"{expected[name][first] if first is not None else ''})"
            )
            + f"  {time.perf_counter() - t0:.0f}s",
            flush=True,
        )
        bad += not same
    print(
        f"{len(names) - bad} of {len(names)} policies identical to {os.path.relpath(args.results, ROOT)} "
        f"(rules {rules.name})"
    )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
