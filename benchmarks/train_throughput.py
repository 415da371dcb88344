"""Training throughput in member drone-steps per second, SGD updates included.

For each approach and environment count, 10 training iterations (rollouts
and all SGD epochs) under one ``lax.scan``, as ``jaxflock train`` runs them,
are compiled ahead of timing, then run a few times; the median time per
iteration gives drone-steps/s. ``--against REV`` compares this tree with
another commit in one run (alternating fresh processes). The
centralised approach trains through brax's own ``ppo.train``: its throughput
is brax's reported ``training/sps`` (environment steps per second of the
training loop) times the N - 1 members each step moves.

    python benchmarks/train_throughput.py            # quick
    python benchmarks/train_throughput.py --full     # more envs and iterations
    python benchmarks/train_throughput.py --smoke    # seconds; checks the script runs

Every approach is timed as the recipes train it and, right after in the same
run, with the CPU kernels (``jaxflock train --step-kernel
--sgd-kernel``: the step kernel in the rollouts, the SGD kernel for the
networks' forward and backward), where they build. With ``--full`` it also
reads ``jaxflock train``'s own figure for vector2 at 64 envs, both ways, each
beside the benchmark's figure timed again just before it.

Writes benchmarks/results/train_throughput.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

from jaxflock.outputs import write_json

HERE = os.path.dirname(os.path.abspath(__file__))


def time_trainer(
    approach: str, envs: int, iterations: int, hidden=(64, 64), chunk: int = 10, kernels: bool = False, **overrides
) -> dict:
    """Median time of one iteration, run as the CLI runs them: ``chunk``
    iterations under one compiled ``lax.scan`` per host call. ``kernels``: with
    the CPU step kernel and the SGD kernel (``jaxflock train --step-kernel
    --sgd-kernel``)."""
    import functools

    import jax

    from jaxflock.learning.ppo import PPOConfig, build_env_params, make_train

    cfg = PPOConfig(
        approach=approach,
        num_envs=envs,
        batch_size=envs,
        num_minibatches=4,
        policy_hidden_layer_sizes=hidden,
        value_hidden_layer_sizes=hidden,
        **dict(overrides, sgd_kernel=kernels, step_kernel=kernels),
    )
    train = make_train(cfg)
    params = build_env_params(cfg)
    state = jax.jit(train.init)(jax.random.PRNGKey(0), params)
    t0 = time.perf_counter()
    run = jax.jit(functools.partial(train.iterations, n=chunk), donate_argnums=(0,)).lower(state, params).compile()
    compile_s = time.perf_counter() - t0
    state, _ = run(state, params)  # warm-up, not timed
    jax.block_until_ready(state)
    times = []
    for _ in range(iterations):
        t0 = time.perf_counter()
        state, metrics = run(state, params)
        jax.block_until_ready((state, metrics))
        times.append((time.perf_counter() - t0) / chunk)
    med = statistics.median(times)
    return {
        "approach": approach,
        "trainer": "jaxflock",
        "kernels": kernels,
        "envs": envs,
        "hidden": list(hidden),
        "chunk": chunk,
        "unroll_length": cfg.unroll_length,
        "batch_size": cfg.batch_size,
        "num_minibatches": cfg.num_minibatches,
        "num_updates_per_batch": cfg.num_updates_per_batch,
        "drone_steps_per_iteration": cfg.drone_steps_per_iteration,
        "iterations": iterations * chunk,
        "compile_s": compile_s,
        "median_iteration_s": med,
        "drone_steps_per_s": cfg.drone_steps_per_iteration / med,
        "min_drone_steps_per_s": cfg.drone_steps_per_iteration / max(times),
        "max_drone_steps_per_s": cfg.drone_steps_per_iteration / min(times),
    }


_WORKER = """
import importlib.util, json, sys
spec = importlib.util.spec_from_file_location("throughput_under_test", sys.argv[1])
mod = importlib.util.module_from_spec(spec)
spec.loader.exec_module(mod)
print(json.dumps(mod.time_trainer(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))))
"""


def against(rev: str, approach: str = "vector2", envs: int = 64, rounds: int = 3, iterations: int = 3) -> dict:
    """This tree's training throughput against commit ``rev``'s, in one run:
    each round times both (each with its own ``time_trainer``, in a fresh
    process with its own package on PYTHONPATH), alternating which goes
    first; medians and their ratio."""
    import subprocess

    from checkout import ROOT as root
    from checkout import checkout

    base, sha = checkout(rev)
    trees = {"baseline": base, "current": root}
    rates = {"baseline": [], "current": []}
    for r in range(rounds):
        order = ("baseline", "current") if r % 2 == 0 else ("current", "baseline")
        for name in order:
            env = dict(os.environ, PYTHONPATH=trees[name], TF_CPP_MIN_LOG_LEVEL="3")
            proc = subprocess.run(
                [
                    sys.executable,
                    "-c",
                    _WORKER,
                    os.path.join(trees[name], "benchmarks", "train_throughput.py"),
                    approach,
                    str(envs),
                    str(iterations),
                ],
                capture_output=True,
                text=True,
                env=env,
                cwd=trees[name],
            )
            if proc.returncode:
                raise RuntimeError(f"{name} run failed: {proc.stderr[-2000:]}")
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            rates[name].append(row["drone_steps_per_s"])
            print(f"round {r + 1} {name:8s} {row['drone_steps_per_s']:12,.0f} drone-steps/s", file=sys.stderr)
    med = {k: statistics.median(v) for k, v in rates.items()}
    return {
        "baseline_commit": sha,
        "approach": approach,
        "envs": envs,
        "rounds": rounds,
        "rates": rates,
        "median": med,
        "ratio_current_over_baseline": med["current"] / med["baseline"],
    }


def time_cli(approach: str, envs: int, chunks: int = 4, chunk: int = 10, kernels: bool = False) -> dict:
    """The rate ``jaxflock train`` itself reports (its progress line and
    ``metrics.csv``) for the configuration :func:`time_trainer` times:
    median over its chunks after the first (the first pays one-off costs)."""
    import csv
    import subprocess
    import tempfile

    from jaxflock.learning.ppo import PPOConfig

    cfg = PPOConfig(approach=approach, num_envs=envs, batch_size=envs, num_minibatches=4)
    out = tempfile.mkdtemp(prefix="jaxflock-cli-rate-")
    cmd = [
        sys.executable,
        "-m",
        "jaxflock",
        "train",
        "--approach",
        approach,
        "--envs",
        str(envs),
        "--batch-size",
        str(envs),
        "--num-minibatches",
        "4",
        "--hidden",
        "64,64",
        "--steps",
        str(cfg.drone_steps_per_iteration * chunk * chunks),
        "--checkpoint-every",
        str(chunk),
        "--out",
        os.path.join(out, "run"),
    ] + (["--sgd-kernel", "--step-kernel"] if kernels else [])
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if proc.returncode:
        raise RuntimeError(f"jaxflock train failed: {proc.stderr[-2000:]}")
    with open(os.path.join(out, "run", "metrics.csv")) as fh:
        rows = list(csv.DictReader(fh))
    rates = [float(r["drone_steps_per_s"]) for r in rows if int(r["iteration"]) % chunk == 0]
    progress = [line for line in proc.stderr.splitlines() if line.startswith("steps ")]
    return {
        "approach": approach,
        "trainer": "jaxflock train (CLI)",
        "kernels": kernels,
        "envs": envs,
        "chunk": chunk,
        "chunk_rates": rates,
        "drone_steps_per_s": statistics.median(rates[1:]),
        "last_progress_line": progress[-1] if progress else None,
    }


def kernels_available() -> bool:
    from jaxflock.native import mlp_kernel, step_kernel

    return step_kernel.available() and mlp_kernel.available()


def time_brax_central(envs: int, env_steps: int, hidden=(64, 64)) -> dict:
    import functools

    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as brax_ppo

    import jaxflock.learning  # noqa: F401  (quiet brax import)
    from jaxflock.learning.brax_central_env import CentralFlockEnv
    from jaxflock.learning.training_sets import build_slot_params, plan_slots

    env = CentralFlockEnv(build_slot_params(plan_slots("small", 9, 0)))
    sps = []

    def progress(step, metrics):
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))

    brax_ppo.train(
        env,
        num_timesteps=env_steps,
        episode_length=1000,
        num_envs=envs,
        batch_size=envs,
        num_minibatches=4,
        unroll_length=20,
        num_updates_per_batch=2,
        normalize_observations=True,
        num_evals=4,
        num_eval_envs=4,
        progress_fn=progress,
        seed=0,
        network_factory=functools.partial(
            ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=hidden, value_hidden_layer_sizes=hidden
        ),
    )
    members = 29
    best = statistics.median(sps) if sps else float("nan")
    return {
        "approach": "central",
        "trainer": "brax.training.agents.ppo.train",
        "envs": envs,
        "hidden": list(hidden),
        "env_steps_per_s": best,
        "drone_steps_per_s": best * members,
        "note": "brax's training/sps (env steps/s of its training epochs) x 29 members",
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--full", action="store_true")
    mode.add_argument("--smoke", action="store_true", help="tiny sizes: checks that the script works")
    parser.add_argument("--out", default=os.path.join(HERE, "results", "train_throughput.json"))
    parser.add_argument(
        "--against",
        metavar="REV",
        default=None,
        help="only compare this tree with commit REV (vector2, 64 envs, alternating rounds); "
        "writes benchmarks/results/train_throughput_vs_<rev>.json",
    )
    args = parser.parse_args(argv)
    if args.against:
        from jaxflock.runtime import machine_info

        result = {
            "benchmark": "train_throughput_against",
            **against(args.against),
            "machine": machine_info(),
            "method": "median drone-steps/s over alternating rounds, each a fresh process timing its own tree",
        }
        out = os.path.join(HERE, "results", f"train_throughput_vs_{result['baseline_commit'][:8]}.json")
        write_json(out, result)
        print(f"current / baseline = {result['ratio_current_over_baseline']:.3f}; wrote {out}", file=sys.stderr)
        return 0

    from jaxflock.runtime import enable_compilation_cache, machine_info, quiet_cache_warnings

    quiet_cache_warnings()
    enable_compilation_cache()
    iterations = 3 if args.full else 1 if args.smoke else 2  # timed calls of 10 iterations each
    rows = []
    envs_list = (64, 256) if args.full else (8,) if args.smoke else (64,)
    names = ("vector2",) if args.smoke else ("vector2", "weights", "vector1", "yawpitch")
    with_kernels = kernels_available()
    for approach in names:
        for envs in envs_list:
            # the kernels' row right after the default one: the same moment of a shared machine
            for kernels in (False, True) if with_kernels and envs == envs_list[0] else (False,):
                row = time_trainer(
                    approach, envs, iterations, hidden=(16, 16) if args.smoke else (64, 64), kernels=kernels
                )
                rows.append(row)
                print(
                    f"{approach:9s} envs {envs:4d}{' kernels' if kernels else '        '} "
                    f"{row['drone_steps_per_s']:12,.0f} drone-steps/s (compile {row['compile_s']:.0f}s)",
                    file=sys.stderr,
                )
    if args.full:
        for kernels in (False, True) if with_kernels else (False,):
            # the benchmark's figure again right before the CLI's: minutes apart, a shared machine drifts by
            # more than the 15 % being checked (a run measured the CLI at 1.37x the figure of 20 minutes before)
            beside = time_trainer("vector2", 64, iterations, hidden=(64, 64), kernels=kernels)["drone_steps_per_s"]
            cli = time_cli("vector2", 64, kernels=kernels)
            cli["benchmark_beside"] = beside
            cli["ratio_to_benchmark"] = cli["drone_steps_per_s"] / beside
            rows.append(cli)
            print(
                f"vector2   envs   64{' kernels' if kernels else '        '} {cli['drone_steps_per_s']:12,.0f} "
                f"drone-steps/s (jaxflock train's own figure, {cli['ratio_to_benchmark']:.2f}x the benchmark's "
                f"{beside:,.0f} timed just before)",
                file=sys.stderr,
            )
    if not args.smoke:
        row = time_brax_central(64, 300_000 if args.full else 120_000)
        rows.append(row)
        print(f"central   envs   64  {row['drone_steps_per_s']:12,.0f} drone-steps/s (brax ppo.train)", file=sys.stderr)
    mode_name = "full" if args.full else "smoke" if args.smoke else "quick"
    result = {
        "benchmark": "train_throughput",
        "mode": mode_name,
        "machine": machine_info(),
        "method": (
            "median wall time of one training iteration (rollouts + all SGD epochs), run 10 per "
            "compiled lax.scan as the CLI runs them, block_until_ready, compile excluded; "
            "drone-steps are member transitions"
        ),
        "rows": rows,
    }
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    write_json(args.out, result)  # atomic: a result file is whole or absent
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
