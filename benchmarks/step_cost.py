"""Per-drone update cost of the jitted boids step, against envs and obstacles.

Each configuration runs ``steps`` steps of 30-drone swarms under one jitted
``lax.scan`` (compiled ahead of timing), timed with ``block_until_ready``,
``--repeats`` times; the median is reported. Swarms start at the middle of
the test path, inside the obstacle field. The cost of a step does not depend
on how many drones are alive (fixed shapes), so ``ns_per_drone_update`` is
median time / (steps * envs * drones).

    python benchmarks/step_cost.py            # quick: envs 1, 64, 256
    python benchmarks/step_cost.py --full     # envs 1, 64, 256, 1024

Writes benchmarks/results/step_cost.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def time_config(scene, envs: int, repeats: int, target_updates: int = 300_000, start_step: int = 3000):
    import jax

    import jaxflock

    env = jaxflock.FlockEnv(scene, "test", num_envs=envs if envs > 1 else None)
    n = scene.n_drones
    steps = int(min(2000, max(10, target_updates // (envs * n))))
    state0 = env.reset(start_step=start_step)
    key = jax.random.PRNGKey(0)
    policy = jaxflock.BoidsPolicy.option(4)
    t0 = time.perf_counter()
    run = env.compile_chunk(policy, steps, state0, key)
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(run(state0, key))  # warm-up, not timed
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(state0, key))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {
        "approach": "boids",
        "envs": envs,
        "drones": n,
        "obstacles": scene.n_obstacles,
        "steps_per_call": steps,
        "repeats": repeats,
        "compile_s": compile_s,
        "median_s": med,
        "min_s": min(times),
        "max_s": max(times),
        "ns_per_drone_update": 1e9 * med / (steps * envs * n),
        "grid_capacity": env.params.grid.capacity,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--full", action="store_true", help="the whole table (envs up to 1024)")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per configuration")
    parser.add_argument("--out", default=os.path.join(HERE, "results", "step_cost.json"))
    args = parser.parse_args(argv)

    from jaxflock.runtime import enable_compilation_cache, machine_info, quiet_cache_warnings

    quiet_cache_warnings()
    enable_compilation_cache()
    from jaxflock.scene import Scene

    envs_list = (1, 64, 256, 1024) if args.full else (1, 64, 256)
    repeats = args.repeats or (7 if args.full else 3)
    obstacle_counts = (0, 750, 1500)
    rows = []
    for obstacles in obstacle_counts:
        scene = Scene.reference(obstacles)
        for envs in envs_list:
            row = time_config(scene, envs, repeats)
            rows.append(row)
            print(f"boids  envs {envs:5d}  obstacles {obstacles:5d}  "
                  f"{row['ns_per_drone_update']:9.1f} ns/drone-update  (K={row['grid_capacity']}, "
                  f"{row['steps_per_call']} steps/call)", file=sys.stderr)
    ratios = {}
    for envs in envs_list:
        by_m = {r["obstacles"]: r["ns_per_drone_update"] for r in rows if r["envs"] == envs}
        ratios[f"envs={envs}: ns(1500 obstacles) / ns(0 obstacles)"] = by_m[1500] / by_m[0]
    result = {
        "benchmark": "step_cost",
        "mode": "full" if args.full else "quick",
        "machine": machine_info(),
        "method": ("median of repeated calls of one compiled lax.scan over `steps_per_call` boids steps "
                   "(option 4, test path from step 3000), block_until_ready, compile excluded"),
        "rows": rows,
        "ratios": ratios,
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(result, fh, indent=1)
    for k, v in ratios.items():
        print(f"{k}: {v:.2f}", file=sys.stderr)
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
