"""Per-drone update cost: boids against envs, obstacles and swarm size; every
learned approach with policy inference; the PyBullet reference; peak memory.

Method: every configuration is one jitted ``lax.scan`` over ``steps_per_call``
steps, compiled ahead of timing, called ``repeats`` times with
``block_until_ready``; the median is reported. Configurations whose ratio
matters are timed round-robin (each round in a fresh, seeded order) so
machine drift hits them alike. Swarms start in the middle of the test path (step 3000), inside the
obstacle field; large swarms start as densely as the paper's 30
(``Scene.large_swarm``). A step's cost does not depend on how many drones are
alive (fixed shapes), so ``ns_per_drone_update`` = time / (steps * envs *
drones). The PyBullet step loops over alive drones: its cost is per alive
drone update.

The ceiling: in the same round-robin as the approaches, calibration kernels
time what XLA CPU attains on this machine at this moment (a fused loop of
dependent multiply-adds over a 4 MB array, the policy's hidden-layer matmul
at the step's size, a streaming pass over the step's working set). Each approach's floor is
its useful flops and bytes per drone-update (counted in
``benchmarks/NOTES.md``) at those rates; ``fraction_of_ceiling`` = floor /
measured time. ``--baseline REV`` also times commit REV's package, loaded in
this process under another name, in the same round-robin (``--full`` does
so against the commit before the speed work), so "x times faster" is a
same-run ratio.

    python benchmarks/step_cost.py            # quick
    python benchmarks/step_cost.py --full     # the README table (a few minutes)
    python benchmarks/step_cost.py --smoke    # seconds; checks the script runs
    python benchmarks/step_cost.py --rules-only   # the rule sets (SPEC 7) beside the default

Writes benchmarks/results/step_cost.json (and step_cost.png).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

from jaxflock.outputs import atomic_path, write_json

HERE = os.path.dirname(os.path.abspath(__file__))
TARGET_UPDATES = 300_000  # drone updates per timed call
#: The commit before issue 12's speed work: ``--full`` times it beside this tree.
SPEED_BASELINE = "76bc543"
#: Useful work of one boids drone-update (30 drones, 750 obstacles), counted in NOTES.md.
USEFUL_FLOPS, USEFUL_BYTES = 1000, 350


def load_baseline(rev: str):
    """Commit ``rev``'s package, imported as ``jaxflock_baseline`` (its
    imports are relative, so the copy runs its own code)."""
    import importlib

    from checkout import checkout

    base, sha = checkout(rev, "jaxflock")
    os.rename(os.path.join(base, "jaxflock"), os.path.join(base, "jaxflock_baseline"))
    sys.path.insert(0, base)
    module = importlib.import_module("jaxflock_baseline")
    module.COMMIT = sha
    return module


def policy_flops(policy, drones: int, approach: str) -> int:
    """Flops per drone-update of the policy network's forward pass (2 per
    multiply-add): one pass per drone, or per swarm for the centralised approach."""
    import jax

    if not hasattr(policy, "policy_params"):
        return 0
    kernels = [
        x
        for path, x in jax.tree_util.tree_leaves_with_path(policy.policy_params)
        if "kernel" in jax.tree_util.keystr(path)
    ]
    per_pass = sum(2 * k.shape[0] * k.shape[1] for k in kernels)
    return int(per_pass // drones if approach == "central" else per_pass)


def kernel_runners(scene, envs: int, names) -> list:
    """The same rollouts with the CPU step kernel, where it builds."""
    from jaxflock.native import step_kernel

    if not step_kernel.available():
        return []
    runners = [
        make_runner(scene, envs, step_kernel=True)
        if a == "boids"
        else make_runner(scene, envs, network_policy(a), approach=a, step_kernel=True)
        for a in names
    ]
    for _, info in runners:
        info["code"] = "this tree + step kernel"
    return runners


def calibration_runners(envs: int, drones: int) -> list:
    """(time one call, info) for the ceiling kernels, sized like the step."""
    import jax
    import jax.numpy as jnp

    def runner(name, body, x, consts, iterations, flops=0, nbytes=0):
        """``iterations`` applications of ``body`` in one compiled loop, like a step chunk
        (so a call's launch cost is spread as thinly as the step's)."""
        fn = lambda x, *c: jax.lax.fori_loop(0, iterations, lambda i, v: body(v, *c), x)  # noqa: E731
        run = jax.jit(fn).lower(x, *consts).compile()
        jax.block_until_ready(run(x, *consts))

        def once() -> float:
            t0 = time.perf_counter()
            jax.block_until_ready(run(x, *consts))
            return time.perf_counter() - t0

        return once, {
            "approach": "ceiling",
            "kernel": name,
            "iterations": iterations,
            "flops": flops * iterations,
            "bytes": nbytes * iterations,
        }

    a, b = jnp.float32(0.999), jnp.float32(0.001)
    # 4 MB, 64 dependent multiply-adds per element in one fusion: what XLA's loop emitter
    # attains on elementwise chains (it is latency-bound per element, as the step's code is)
    fma_n, fma_reps = 1 << 20, 64

    def fma(x, a, b):
        for _ in range(fma_reps):
            x = x * a + b
        return x

    rows = envs * drones
    stream_n = max(1 << 14, rows * USEFUL_BYTES // 8)  # the step's working set, read once and written once
    return [
        runner("fma", fma, jnp.linspace(0, 1, fma_n, dtype=jnp.float32), (a, b), 10, flops=2 * fma_reps * fma_n),
        runner(
            "matmul",
            lambda x, w: jnp.tanh(x @ w),
            jnp.ones((rows, 64), jnp.float32),
            (jnp.full((64, 64), 0.01, jnp.float32),),
            max(10, 300_000 // rows),
            flops=2 * rows * 64 * 64,
        ),
        runner(
            "stream",
            lambda x, a, b: x * a + b,
            jnp.ones(stream_n, jnp.float32),
            (a, b),
            max(10, (20 << 20) // stream_n),
            nbytes=8 * stream_n,
        ),
    ]


def ceiling_rates(rows: list[dict]) -> dict:
    """Attained GFLOP/s (fma, matmul) and GB/s (stream) of the calibration rows."""
    out = {}
    for r in rows:
        if r["approach"] == "ceiling":
            work = r["flops"] or r["bytes"]
            r["rate"] = work / r["median_s"] / 1e9
            out[r["kernel"]] = r["rate"]
    return out


def add_fractions(rows: list[dict], rates: dict) -> None:
    """Each drone-step row's floor (useful work at the attained rates) and fraction of it."""
    for r in rows:
        if r["approach"] == "ceiling" or "ns_per_drone_update" not in r:
            continue
        mlp = r.get("policy_flops", 0)
        flop_ns = USEFUL_FLOPS / rates["fma"] + mlp / rates["matmul"]
        byte_ns = USEFUL_BYTES / rates["stream"]
        r["useful_flops"], r["useful_bytes"] = USEFUL_FLOPS + mlp, USEFUL_BYTES
        r["floor_ns"] = max(flop_ns, byte_ns)
        r["fraction_of_ceiling"] = r["floor_ns"] / r["ns_per_drone_update"]


def network_policy(approach: str, hidden=(64, 64), pkg=None):
    """A freshly initialised 2x64 policy: inference costs what a trained one does."""
    import importlib

    import jax
    from brax.training.acme import running_statistics, specs

    import jaxflock.learning  # noqa: F401  (first: it keeps brax's import chatter quiet)

    name = (pkg or jaxflock).__name__
    NetworkPolicy = importlib.import_module(f"{name}.learning.network_policy").NetworkPolicy
    make_networks = importlib.import_module(f"{name}.learning.networks").make_networks
    nets = make_networks(approach, tuple(hidden), tuple(hidden))
    try:  # the layered package; a baseline commit from before the layers kept it at the top
        approaches = importlib.import_module(f"{name}.task.approaches")
    except ModuleNotFoundError:
        approaches = importlib.import_module(f"{name}.approaches")
    spec = approaches.get(approach)
    return NetworkPolicy(
        running_statistics.init_state(specs.Array((spec.obs_size,), jax.numpy.float32)),
        nets.policy_network.init(jax.random.PRNGKey(0)),
        approach=approach,
        policy_hidden=tuple(hidden),
        value_hidden=tuple(hidden),
    )


def make_runner(
    scene,
    envs: int,
    policy=None,
    approach: str = "boids",
    start_step: int = 3000,
    neighbour_list=None,
    steps: int | None = None,
    pkg=None,
    step_kernel: bool = False,
    rules=None,
):
    """(time one call, info) for a compiled rollout of ``envs`` copies of ``scene``
    (with ``pkg``, another copy of the package: scene and policy from it too;
    ``step_kernel`` explicit; ``rules`` a :class:`jaxflock.Rules`, default SPEC 3's)."""
    import jax

    jaxflock = pkg or __import__("jaxflock")
    kernel = {} if pkg is not None else {"step_kernel": step_kernel}  # older packages have no such option
    if rules is not None:
        kernel["rules"] = rules
    env = jaxflock.FlockEnv(scene, "test", num_envs=envs if envs > 1 else None, neighbour_list=neighbour_list, **kernel)
    n = scene.n_drones
    steps = steps or int(min(2000, max(10, TARGET_UPDATES // (envs * n))))
    state0 = env.refresh_neighbours(env.reset(start_step=start_step))
    key = jax.random.PRNGKey(0)
    policy = policy or jaxflock.BoidsPolicy.option(4)
    t0 = time.perf_counter()
    run = env.compile_chunk(policy, steps, state0, key)
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(run(state0, key))  # warm-up, not timed

    def once() -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(run(state0, key))
        return time.perf_counter() - t0

    spec = env.params.list_spec
    info = {
        "approach": approach,
        "envs": envs,
        "drones": n,
        "obstacles": scene.n_obstacles,
        "neighbours": "all pairs" if spec is None else f"list (capacity {spec.capacity})",
        "steps_per_call": steps,
        "compile_s": compile_s,
        "grid_capacity": env.params.grid.capacity,
        "policy_flops": policy_flops(policy, n, approach),
        "code": "this tree" if pkg is None else f"baseline {pkg.COMMIT[:8]}",
        "rules": "default" if rules is None else rules.name,
    }
    return once, info


RULE_SETS = ("default", "contacts=boxes,removal=one-sided", "update=sequential", "paper")
#: The rule sets timed with the CPU step kernels too: the default's step kernel and the
#: sequential kernel (a synchronous step with box contacts has no kernel).
KERNEL_RULE_SETS = ("default", "update=sequential", "paper")


def time_rules(scene, envs_values, repeats: int, log) -> list[dict]:
    """Boids option 4 under each of RULE_SETS, and with the CPU kernels under
    KERNEL_RULE_SETS (where built), one round-robin per environment count;
    each row's cost as a ratio to the default's with the same kernel setting."""
    from jaxflock.native import sequential_kernel, step_kernel
    from jaxflock.sim.rules import Rules

    kernels = step_kernel.available() and sequential_kernel.available()
    configs = [(r, False) for r in RULE_SETS] + ([(r, True) for r in KERNEL_RULE_SETS] if kernels else [])
    rows = []
    for envs in envs_values:
        runners = [make_runner(scene, envs, rules=Rules.parse(r), step_kernel=k) for r, k in configs]
        batch = time_interleaved(runners, repeats)
        for row, (_, k) in zip(batch, configs):
            row["step_kernel"] = k
        for r in batch:
            base = next(b for b in batch if b["rules"] == "default" and b["step_kernel"] == r["step_kernel"])
            r["ratio_to_default_rules"] = r["ns_per_drone_update"] / base["ns_per_drone_update"]
            log(
                f"rules     envs {envs:5d} {r['rules']:34s} kernel {'on ' if r['step_kernel'] else 'off'} "
                f"{r['ns_per_drone_update']:9.1f} ns ({r['ratio_to_default_rules']:.2f}x default)"
            )
        rows += batch
    return rows


def time_interleaved(runners: list, repeats: int) -> list[dict]:
    """Round-robin timing, in a fresh (seeded) order each round so that no
    configuration always follows the same one; median per runner."""
    import random

    order = random.Random(0)
    times = [[] for _ in runners]
    for _ in range(repeats):
        for k in order.sample(range(len(runners)), len(runners)):
            times[k].append(runners[k][0]())
    rows = []
    for (_, info), ts in zip(runners, times):
        med = statistics.median(ts)
        row = dict(info, repeats=repeats, median_s=med, min_s=min(ts), max_s=max(ts))
        if "steps_per_call" in info:
            row["ns_per_drone_update"] = 1e9 * med / (info["steps_per_call"] * info["envs"] * info["drones"])
        rows.append(row)
    return rows


def time_pybullet(scene, steps: int, repeats: int, start_step: int = 3000) -> dict:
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


MEMORY_SCRIPT = """
import json, resource, sys, time
import jax, jaxflock
from jaxflock.runtime import enable_compilation_cache
enable_compilation_cache()
scene = jaxflock.Scene.reference(1500)
envs = int(sys.argv[1])
# one parameter set per environment (as with per-environment random fields), the stricter case
env = jaxflock.FlockEnv([scene] * envs, "test")
state = env.reset(start_step=3000)
key = jax.random.PRNGKey(0)
run = env.compile_chunk(jaxflock.BoidsPolicy.option(4), 10, state, key)
compiled = env._compiled[[k for k in env._compiled if isinstance(k, tuple) and k[0] == "compiled"][0]]
mem = compiled.memory_analysis()
jax.block_until_ready(run(state, key))
leaves = jax.tree_util.tree_leaves((env.params, state))
print(json.dumps({"envs": envs, "drones": 30, "obstacles": 1500,
    "params_and_state_bytes": int(sum(x.nbytes for x in leaves)),
    "xla_argument_bytes": int(mem.argument_size_in_bytes), "xla_temp_bytes": int(mem.temp_size_in_bytes),
    "xla_output_bytes": int(mem.output_size_in_bytes),
    "peak_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
"""


def measure_memory(envs: int = 1024) -> dict:
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.run(
        [sys.executable, "-c", MEMORY_SCRIPT, str(envs)], capture_output=True, text=True, env=env, timeout=1800
    )
    if proc.returncode:
        raise RuntimeError(proc.stderr[-2000:])
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    row["fits_2_gib"] = row["peak_rss_bytes"] < 2 * 1024**3
    return row


def plot(result: dict, path: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    rows = result["envs_obstacles"]
    for m in sorted({r["obstacles"] for r in rows}):
        sel = sorted((r for r in rows if r["obstacles"] == m), key=lambda r: r["envs"])
        a.plot([r["envs"] for r in sel], [r["ns_per_drone_update"] for r in sel], marker="o", label=f"{m} obstacles")
    for r in result["approaches"]:
        if r["approach"] != "boids" and r["code"] == "this tree":
            a.scatter([r["envs"]], [r["ns_per_drone_update"]], marker="x")
            a.annotate(
                f"{r['approach']} ({r['fraction_of_ceiling']:.0%} of ceiling)",
                (r["envs"], r["ns_per_drone_update"]),
                fontsize=7,
            )
    a.axhline(100, color="gray", linestyle=":", label="100 ns target (boids)")
    a.set_xscale("log")
    a.set_yscale("log")
    a.set_xlabel("environments")
    a.set_ylabel("ns per drone update")
    a.set_title("30 drones: boids (lines), learned approaches at 750 obstacles (x)")
    a.legend(fontsize=7)
    for mode in ("all pairs", "list"):
        sel = sorted(
            (r for r in result["drones"] if r["neighbours"].startswith(mode) and r["code"] == "this tree"),
            key=lambda r: r["drones"],
        )
        if sel:
            b.plot([r["drones"] for r in sel], [r["ns_per_drone_update"] for r in sel], marker="o", label=mode)
    b.set_xscale("log")
    b.set_yscale("log")
    b.set_xlabel("drones in the swarm (one environment, 750 obstacles)")
    b.set_ylabel("ns per drone update")
    b.set_title("swarm size")
    b.legend(fontsize=8)
    for ax in (a, b):
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--full", action="store_true", help="the whole table")
    mode.add_argument("--smoke", action="store_true", help="tiny sizes: checks that the script works")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per configuration")
    parser.add_argument(
        "--baseline",
        metavar="REV",
        default=None,
        help=f"also time commit REV's package in the same round-robin (default with --full: "
        f"{SPEED_BASELINE}, the commit before the speed work; 'none' to skip)",
    )
    parser.add_argument(
        "--rules-only",
        action="store_true",
        help="only the rule sets beside the default (writes step_cost_rules.json unless --out)",
    )
    parser.add_argument("--out", default=None, help="result file (default benchmarks/results/step_cost.json)")
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = os.path.join(HERE, "results", "step_cost_rules.json" if args.rules_only else "step_cost.json")

    from jaxflock.runtime import enable_compilation_cache, machine_info, quiet_cache_warnings

    quiet_cache_warnings()
    enable_compilation_cache()
    from jaxflock.sim.scene import Scene

    if args.full:
        envs_list, drones_list, approach_envs, repeats = (1, 64, 256, 1024), (30, 100, 300, 1000, 4096), (1, 256), 9
    elif args.smoke:
        envs_list, drones_list, approach_envs, repeats = (1, 8), (30, 200), (8,), 2
    else:
        envs_list, drones_list, approach_envs, repeats = (1, 64, 256), (30, 300, 1000), (256,), 5
    repeats = args.repeats or repeats
    log = lambda text: print(text, file=sys.stderr, flush=True)  # noqa: E731
    result = {
        "benchmark": "step_cost",
        "mode": "full" if args.full else "smoke" if args.smoke else "quick",
        "machine": machine_info(),
        "method": __doc__.split("\n\n")[1].replace("\n", " "),
    }

    if args.rules_only:
        result["rules"] = time_rules(Scene.reference(750), (1, 64, 256), repeats, log)
        os.makedirs(os.path.dirname(args.out), exist_ok=True)
        write_json(args.out, result)
        log(f"wrote {args.out}")
        return 0

    # 1. boids against envs and obstacles (obstacle counts of one env count round-robin)
    obstacle_counts = (0, 750) if args.smoke else (0, 750, 1500)
    scenes = {m: Scene.reference(m) for m in obstacle_counts}
    rows = []
    for envs in envs_list:
        batch = time_interleaved([make_runner(scenes[m], envs) for m in obstacle_counts], repeats)
        rows += batch
        for r in batch:
            log(
                f"boids     envs {envs:5d} obstacles {r['obstacles']:5d} {r['ns_per_drone_update']:9.1f} ns (K={r['grid_capacity']})"
            )
    result["envs_obstacles"] = rows

    # 1b. the rule sets (SPEC 7) beside the default
    result["rules"] = time_rules(scenes[750], sorted({1, max(approach_envs)}), repeats, log)

    # 2. every approach with its policy's inference, against boids at the same envs, beside the
    #    calibration kernels (the ceiling) and, with a baseline, the baseline's package: one round-robin
    baseline_rev = args.baseline or (SPEED_BASELINE if args.full else None)
    baseline = None if baseline_rev in (None, "none") else load_baseline(baseline_rev)
    approach_rows = []
    names = ("vector2",) if args.smoke else ("weights", "central", "vector1", "vector2", "yawpitch")
    against = ("boids",) if args.smoke else ("boids",) + names
    for envs in approach_envs:
        runners = [make_runner(scenes[750], envs)] + [
            make_runner(scenes[750], envs, network_policy(a), approach=a) for a in names
        ]
        if baseline is not None:
            old_scene = baseline.Scene.reference(750)
            runners += [
                make_runner(old_scene, envs, pkg=baseline)
                if a == "boids"
                else make_runner(old_scene, envs, network_policy(a, pkg=baseline), approach=a, pkg=baseline)
                for a in against
            ]
        runners += kernel_runners(scenes[750], envs, against)
        runners += calibration_runners(envs, 30)
        batch = time_interleaved(runners, repeats)
        rates = ceiling_rates(batch)
        add_fractions(batch, rates)
        mine = {r["approach"]: r for r in batch if r.get("code") == "this tree"}
        kernel = {r["approach"]: r for r in batch if r.get("code") == "this tree + step kernel"}
        for name, r in kernel.items():
            r["ratio_to_xla_step"] = r["ns_per_drone_update"] / mine[name]["ns_per_drone_update"]
        for r in batch:
            if r["approach"] == "ceiling":
                unit = "GB/s" if r["kernel"] == "stream" else "GFLOP/s"
                log(f"ceiling   envs {envs:5d} {r['kernel']:8s} {r['rate']:9.1f} {unit}")
                continue
            r["ratio_to_boids"] = r["ns_per_drone_update"] / mine["boids"]["ns_per_drone_update"]
            if r["code"].startswith("baseline"):
                for own in (mine, kernel):
                    if r["approach"] in own:
                        own[r["approach"]]["ratio_to_baseline"] = (
                            own[r["approach"]]["ns_per_drone_update"] / r["ns_per_drone_update"]
                        )
        for r in batch:
            if r["approach"] != "ceiling":
                log(
                    f"{r['approach']:9s} envs {envs:5d} obstacles   750 {r['ns_per_drone_update']:9.1f} ns "
                    f"({r['fraction_of_ceiling']:.1%} of ceiling, {r['ratio_to_boids']:.2f}x boids; {r['code']})"
                )
        approach_rows += batch
    result["approaches"] = [r for r in approach_rows if r["approach"] != "ceiling"]
    result["ceiling"] = [r for r in approach_rows if r["approach"] == "ceiling"]
    result["useful_work_per_drone_update"] = {
        "flops": USEFUL_FLOPS,
        "bytes": USEFUL_BYTES,
        "policy": "plus 2 flops per multiply-add of the policy network",
    }
    if baseline is not None:
        result["baseline_commit"] = baseline.COMMIT

    # 3. swarm size: all pairs against neighbour lists, one environment
    runners = []
    for n in drones_list:
        scene = Scene.large_swarm(n, 750)
        for use_list in (False, True):
            if (not use_list and n > 1000) or (use_list and n < 100):
                continue
            runners.append(make_runner(scene, 1, neighbour_list=use_list, start_step=0))
    if baseline is not None:  # the swarm-size ratio of the baseline, in the same round-robin
        for n in (min(drones_list), max(drones_list)):
            runners.append(
                make_runner(baseline.Scene.large_swarm(n, 750), 1, neighbour_list=n > 150, start_step=0, pkg=baseline)
            )
    drone_rows = time_interleaved(runners, repeats)
    for r in drone_rows:
        log(f"boids     drones {r['drones']:5d} {r['neighbours']:22s} {r['ns_per_drone_update']:9.1f} ns ({r['code']})")
    result["drones"] = drone_rows

    # 4. the PyBullet reference
    bullet_rows = [
        time_pybullet(scenes[m], steps=10 if args.smoke else 30, repeats=min(repeats, 3))
        for m in ((750,) if args.smoke else (0, 750))
    ]
    for r in bullet_rows:
        log(f"pybullet  obstacles {r['obstacles']:5d} {r['ns_per_drone_update']:9.1f} ns")
    result["pybullet"] = bullet_rows

    # 5. memory
    if args.full:
        result["memory"] = measure_memory(1024)
        log(
            f"memory 1024 envs x 30 drones x 1500 obstacles: peak RSS {result['memory']['peak_rss_bytes'] / 2**20:.0f} MiB"
        )

    # ratios, each from one round-robin group
    ns = lambda rows, **kw: next(r["ns_per_drone_update"] for r in rows if all(r[k] == v for k, v in kw.items()))  # noqa: E731
    ratios = {}
    for envs in envs_list:
        ratios[f"envs={envs}: ns({max(obstacle_counts)} obstacles) / ns(0 obstacles)"] = ns(
            rows, envs=envs, obstacles=max(obstacle_counts)
        ) / ns(rows, envs=envs, obstacles=0)
    for b in bullet_rows:
        for envs in (1, max(envs_list)):
            ratios[f"obstacles={b['obstacles']}: pybullet / jax(envs={envs})"] = b["ns_per_drone_update"] / ns(
                rows, envs=envs, obstacles=b["obstacles"]
            )
    big = max(drones_list)

    def auto(n, code="this tree"):
        return next(
            r
            for r in drone_rows
            if r["drones"] == n and r["code"] == code and r["neighbours"].startswith("list" if n > 150 else "all pairs")
        )

    ratios[f"drones={big} / drones=30 (automatic neighbour search, 1 env)"] = (
        auto(big)["ns_per_drone_update"] / auto(30)["ns_per_drone_update"]
    )
    if baseline is not None:
        old_code = f"baseline {baseline.COMMIT[:8]}"
        ratios[f"drones={big} / drones=30 (automatic neighbour search, 1 env), baseline"] = (
            auto(big, old_code)["ns_per_drone_update"] / auto(30, old_code)["ns_per_drone_update"]
        )
    result["ratios"] = ratios
    targets = {}
    for code, label in (("this tree", ""), ("this tree + step kernel", " (step kernel)")):
        at = [r for r in approach_rows if r.get("code") == code and r["envs"] >= 256]
        row = lambda name: next((r for r in at if r["approach"] == name), None)  # noqa: E731
        if row("boids"):
            targets[f"boids{label} <= 100 ns (30 drones, 750 obstacles, 256 envs)"] = row("boids")[
                "ns_per_drone_update"
            ]
            if "ratio_to_baseline" in row("boids"):
                targets[f"boids{label}: this tree / baseline <= 0.5 (same run)"] = row("boids")["ratio_to_baseline"]
        if row("vector2"):
            targets[f"vector2{label} with policy <= 250 ns"] = row("vector2")["ns_per_drone_update"]
        if row("vector1"):
            targets[f"vector1{label} with policy <= 600 ns"] = row("vector1")["ns_per_drone_update"]
        for name in names:  # "2x or more for every learned approach with its policy"
            if row(name) and "ratio_to_baseline" in row(name):
                targets[f"{name}{label} with policy: this tree / baseline <= 0.5"] = row(name)["ratio_to_baseline"]
    targets[f"drones {big}: <= 1.85x the cost at 30"] = ratios[
        f"drones={big} / drones=30 (automatic neighbour search, 1 env)"
    ]
    if baseline is not None:  # "no worse than today": against the baseline's own ratio in this run
        targets[f"drones {big}: ratio / baseline's ratio <= 1 (same run)"] = (
            ratios[f"drones={big} / drones=30 (automatic neighbour search, 1 env)"]
            / ratios[f"drones={big} / drones=30 (automatic neighbour search, 1 env), baseline"]
        )
    for envs in envs_list:
        if envs >= 256:
            targets[f"envs={envs}: 1500 / 0 obstacles <= 1.38"] = ratios[
                f"envs={envs}: ns({max(obstacle_counts)} obstacles) / ns(0 obstacles)"
            ]
    result["targets"] = targets
    for k, v in list(ratios.items()) + list(targets.items()):
        log(f"{k}: {v:.2f}")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    write_json(args.out, result)  # atomic: a result file is whole or absent
    if not args.smoke:
        plot(result, os.path.splitext(args.out)[0] + ".png")
    log(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
