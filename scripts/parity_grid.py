"""Whole-episode parity grid for docs/parity.md (SPEC 6.2, re-synchronised windows).

Runs ``jaxflock replay --resync W`` (in float64) for boids options 1-4 on every
shipped path through the reference fields of 750 and 1500 obstacles, and
writes ``docs/parity/resync_grid.json`` and the markdown table it prints.

    python scripts/parity_grid.py            # the whole grid (about 15 minutes on 2 cores)
    python scripts/parity_grid.py --quick    # options 2 and 4, path test, 750 obstacles, 600 steps
"""

import argparse
import json
import os
import sys
import time

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # see jaxflock.runtime.quiet_cache_warnings

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxflock import BoidsPolicy, Scene  # noqa: E402
from jaxflock.parity.compare import replay_windows  # noqa: E402
from jaxflock.runtime import enable_compilation_cache, machine_info  # noqa: E402
from jaxflock.sim.paths import SHIPPED  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=int, default=100)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--out", default=os.path.join(os.path.dirname(__file__), "..", "docs", "parity", "resync_grid.json")
    )
    args = ap.parse_args(argv)
    enable_compilation_cache()
    options, paths, counts, steps = (1, 2, 3, 4), SHIPPED, (750, 1500), None
    if args.quick:
        options, paths, counts, steps = (2, 4), ("test",), (750,), 600
    rows = []
    for m in counts:
        scene = Scene.reference(m)
        for path in paths:
            for k in options:
                t0 = time.perf_counter()
                r = replay_windows(scene, path, BoidsPolicy.option(k), window=args.window, steps=steps).to_json()
                row = {
                    "option": k,
                    "path": path,
                    "obstacles": m,
                    "steps": r["steps"],
                    "windows": r["windows"],
                    "windows_agree": r["windows_agree"],
                    "events": r["events"],
                    "max_window_position_error": r["max_window_position_error"],
                    "agree": r["agree"],
                    "alive_end": r["alive_end_jax"],
                    "seconds": time.perf_counter() - t0,
                }
                rows.append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
    result = {
        "window": args.window,
        "precision": "float64",
        "tolerance": 1e-6,
        "command": "jaxflock replay --resync {window} --option K --path P --obstacles M",
        "rows": rows,
        "machine": machine_info(),
    }
    tmp = args.out + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(result, fh, indent=1)
    os.replace(tmp, args.out)
    print("| obstacles | path | option | steps | windows agreeing | removal events | max error in a window |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['obstacles']} | {r['path']} | {r['option']} | {r['steps']} | {r['windows_agree']} / {r['windows']}"
            f" | {r['events']} | {r['max_window_position_error']:.1e} |"
        )
    return 0 if all(r["agree"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
