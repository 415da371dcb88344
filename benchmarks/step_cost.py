"""Per-drone update cost of the jitted boids step, against envs and obstacles,
and of the PyBullet reference environment's step, as ratios from the same run.

Each configuration runs ``steps`` steps of 30-drone swarms under one jitted
``lax.scan`` (compiled ahead of timing), timed with ``block_until_ready``,
``--repeats`` times; the median is reported. Swarms start at the middle of
the test path, inside the obstacle field. The cost of a step does not depend
on how many drones are alive (fixed shapes), so ``ns_per_drone_update`` is
median time / (steps * envs * drones). The PyBullet step loops over alive
drones, so its cost is per alive drone update.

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


def make_runner(scene, envs: int, target_updates: int = 300_000, start_step: int = 3000):
    """A compiled boids rollout of ``steps`` steps for ``envs`` copies of ``scene``."""
    import jax

    import jaxflock

    env = jaxflock.FlockEnv(scene, "test", num_envs=envs if envs > 1 else None)
    n = scene.n_drones
    steps = int(min(2000, max(10, target_updates // (envs * n))))
    state0 = env.reset(start_step=start_step)
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    run = env.compile_chunk(jaxflock.BoidsPolicy.option(4), steps, state0, key)
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(run(state0, key))  # warm-up, not timed

    def once() -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(run(state0, key))
        return time.perf_counter() - t0

    info = {"approach": "boids", "envs": envs, "drones": n, "obstacles": scene.n_obstacles,
            "steps_per_call": steps, "compile_s": compile_s, "grid_capacity": env.params.grid.capacity}
    return once, info


def time_interleaved(runners: list, repeats: int) -> list[dict]:
    """Time several runners round-robin (A B C A B C ...), so machine drift
    hits all alike; median per runner."""
    times = [[] for _ in runners]
    for _ in range(repeats):
        for k, (once, _) in enumerate(runners):
            times[k].append(once())
    rows = []
    for (once, info), ts in zip(runners, times):
        med = statistics.median(ts)
        rows.append(dict(info, repeats=repeats, median_s=med, min_s=min(ts), max_s=max(ts),
                         ns_per_drone_update=1e9 * med / (info["steps_per_call"] * info["envs"] * info["drones"])))
    return rows


def time_pybullet(scene, steps: int, repeats: int, start_step: int = 3000):
    """Per-drone cost of the PyBullet reference step (ns per alive drone update)."""
    import jaxflock
    from jaxflock.parity import BulletFlockEnv

    policy = jaxflock.BoidsPolicy.option(4)
    bullet = BulletFlockEnv(scene, "test", visuals=False)
    per_update = []
    try:
        for _ in range(repeats):
            bullet.reset(start_step)
            updates, seconds = 0, 0.0
            while updates < steps * scene.n_drones:
                if bullet.done:
                    bullet.reset(start_step)
                alive = int(bullet.alive.sum())
                t0 = time.perf_counter()
                bullet.step(policy)
                seconds += time.perf_counter() - t0
                updates += alive
            per_update.append(1e9 * seconds / updates)
    finally:
        bullet.close()
    return {
        "approach": "boids",
        "engine": "pybullet",
        "envs": 1,
        "drones": scene.n_drones,
        "obstacles": scene.n_obstacles,
        "steps_per_repeat": steps,
        "repeats": repeats,
        "ns_per_drone_update": statistics.median(per_update),
        "min_ns": min(per_update),
        "max_ns": max(per_update),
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
    repeats = args.repeats or (9 if args.full else 5)
    obstacle_counts = (0, 750, 1500)
    scenes = {m: Scene.reference(m) for m in obstacle_counts}
    rows = []
    for envs in envs_list:
        # the obstacle counts of one env count are timed interleaved: their ratio is what matters
        batch = time_interleaved([make_runner(scenes[m], envs) for m in obstacle_counts], repeats)
        rows += batch
        for row in batch:
            print(f"boids  envs {envs:5d}  obstacles {row['obstacles']:5d}  "
                  f"{row['ns_per_drone_update']:9.1f} ns/drone-update  (K={row['grid_capacity']}, "
                  f"{row['steps_per_call']} steps/call)", file=sys.stderr)
    bullet_rows = []
    for obstacles in (0, 750):
        row = time_pybullet(Scene.reference(obstacles), steps=60 if args.full else 30, repeats=repeats)
        bullet_rows.append(row)
        print(f"pybullet reference  obstacles {obstacles:5d}  {row['ns_per_drone_update']:9.1f} ns/drone-update",
              file=sys.stderr)
    ratios = {}
    for b in bullet_rows:
        for envs in (1, max(envs_list)):
            jax_ns = next(r["ns_per_drone_update"] for r in rows if r["envs"] == envs and r["obstacles"] == b["obstacles"])
            ratios[f"obstacles={b['obstacles']}: pybullet / jax(envs={envs})"] = b["ns_per_drone_update"] / jax_ns
    for envs in envs_list:
        by_m = {r["obstacles"]: r["ns_per_drone_update"] for r in rows if r["envs"] == envs}
        ratios[f"envs={envs}: ns(1500 obstacles) / ns(0 obstacles)"] = by_m[1500] / by_m[0]
    result = {
        "benchmark": "step_cost",
        "mode": "full" if args.full else "quick",
        "machine": machine_info(),
        "method": ("median of repeated calls of one compiled lax.scan over `steps_per_call` boids steps "
                   "(option 4, test path from step 3000), block_until_ready, compile excluded; the three "
                   "obstacle counts of one env count timed round-robin"),
        "rows": rows,
        "pybullet_rows": bullet_rows,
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
