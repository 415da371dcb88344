"""Where the time goes: XLA's own per-fusion timings of one rollout chunk
(boids or a learned approach) or of one training iteration, from a JAX
profiler trace (the CPU runtime records every fusion it runs).

Each fusion's total time per call is listed with its count per call, its
output shape and the source lines XLA names for it, so a slow pattern can be
found before anything is rewritten (``benchmarks/NOTES.md`` reads these).
Times are summed over both cores' threads, so they add up to more than the
wall time.

    python benchmarks/profile_step.py                       # boids, 256 envs, 750 obstacles
    python benchmarks/profile_step.py --approach vector1    # with a 2x64 policy
    python benchmarks/profile_step.py --approach vector2 --step-kernel   # the step kernel's program
    python benchmarks/profile_step.py --train vector2       # one PPO iteration, 64 envs
    python benchmarks/profile_step.py --smoke               # seconds; checks the script runs

Writes benchmarks/results/profile_<what>.json (``profile_step_<approach>_step_kernel.json``
for the step kernel's program).
"""

from __future__ import annotations

import argparse
import collections
import functools
import glob
import gzip
import json
import os
import re
import shutil
import sys
import tempfile
import time

from jaxflock.outputs import write_json

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def fusion_table(hlo_text: str) -> dict[str, dict]:
    """Output shape and source op of every named instruction in optimised HLO text."""
    out = {}
    for line in hlo_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = (\S+) ", line)
        if m:
            source = re.search(r'op_name="([^"]*)"', line)
            out[m.group(1)] = {
                "shape": m.group(2).split("{")[0],
                "source": "/".join(source.group(1).split("/")[-2:]) if source else "",
            }
    return out


def profile(run, calls: int, hlo_text: str, top: int) -> dict:
    """Trace ``calls`` calls of ``run()`` and sum the runtime's events by name."""
    import jax

    trace_dir = tempfile.mkdtemp(prefix="jaxflock-trace-")
    try:
        jax.profiler.start_trace(trace_dir, create_perfetto_trace=True)
        t0 = time.perf_counter()
        for _ in range(calls):
            jax.block_until_ready(run())
        wall = (time.perf_counter() - t0) / calls
        jax.profiler.stop_trace()
        files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True))
        if not files:
            raise RuntimeError("the profiler wrote no trace (is this JAX built with the profiler?)")
        with gzip.open(files[-1]) as fh:
            events = json.load(fh)
    finally:
        shutil.rmtree(trace_dir, ignore_errors=True)
    events = events["traceEvents"] if isinstance(events, dict) else events
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        name = e.get("name", "")
        if (
            e.get("ph") == "X"
            and not name.startswith(("$", "end: "))
            and "Thunk" not in name
            and "Pjit" not in name
            and "PjRt" not in name
        ):
            total[name] += e["dur"]
            count[name] += 1
    shapes = fusion_table(hlo_text)
    rows = [
        {"name": k, "ms_per_call": v / 1e3 / calls, "count_per_call": count[k] / calls, **shapes.get(k, {})}
        for k, v in total.most_common(top)
    ]
    return {"wall_ms_per_call": wall * 1e3, "summed_ms_per_call": sum(total.values()) / 1e3 / calls, "top": rows}


def step_target(approach: str, envs: int, obstacles: int, steps: int, step_kernel: bool = False):
    import jax
    from step_cost import network_policy

    import jaxflock

    env = jaxflock.FlockEnv(jaxflock.Scene.reference(obstacles), "test", num_envs=envs, step_kernel=step_kernel)
    state = env.reset(start_step=3000)
    policy = jaxflock.BoidsPolicy.option(4) if approach == "boids" else network_policy(approach)
    key = jax.random.PRNGKey(0)
    compiled = env._chunk_fn(steps).lower(env.params, state, policy, key, steps).compile()
    run = functools.partial(compiled, env.params, state, policy, key, steps)
    return (
        run,
        compiled.as_text(),
        {
            "what": "rollout chunk",
            "approach": approach,
            "envs": envs,
            "obstacles": obstacles,
            "steps_per_call": steps,
            "drones": 30,
            "step_kernel": bool(env.params.step_kernel),
        },
    )


def train_target(approach: str, envs: int, sgd_kernel: bool = False, step_kernel: bool = False):
    import jax

    from jaxflock.learning.ppo import PPOConfig, build_env_params, make_train

    cfg = PPOConfig(
        approach=approach,
        num_envs=envs,
        batch_size=envs,
        num_minibatches=4,
        sgd_kernel=sgd_kernel,
        step_kernel=step_kernel,
    )
    train = make_train(cfg)
    params = build_env_params(cfg)
    state = jax.jit(train.init)(jax.random.PRNGKey(0), params)
    compiled = jax.jit(functools.partial(train.iterations, n=1)).lower(state, params).compile()
    return (
        functools.partial(compiled, state, params),
        compiled.as_text(),
        {
            "what": "training iteration",
            "approach": approach,
            "envs": envs,
            "drone_steps_per_call": cfg.drone_steps_per_iteration,
            "sgd_kernel": sgd_kernel,
            "step_kernel": step_kernel,
        },
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--approach", default="boids", help="boids (default) or a learned approach with a 2x64 policy")
    parser.add_argument("--train", metavar="APPROACH", default=None, help="profile one PPO iteration instead")
    parser.add_argument("--sgd-kernel", action="store_true", help="with --train: SGD through the CPU kernel")
    parser.add_argument("--step-kernel", action="store_true", help="step with the CPU step kernel")
    parser.add_argument("--envs", type=int, default=None, help="environments (default 256; 64 with --train)")
    parser.add_argument("--obstacles", type=int, default=750)
    parser.add_argument("--top", type=int, default=25, help="fusions listed")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes: checks that the script works")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)

    from jaxflock.runtime import enable_compilation_cache, machine_info, quiet_cache_warnings

    quiet_cache_warnings()
    enable_compilation_cache()
    if args.train:
        run, hlo, info = train_target(
            args.train, 8 if args.smoke else args.envs or 64, args.sgd_kernel, args.step_kernel
        )
        calls = 1 if args.smoke else 3
        name = f"train_{args.train}" + ("_sgd_kernel" if args.sgd_kernel else "")
    else:
        run, hlo, info = step_target(
            args.approach,
            8 if args.smoke else args.envs or 256,
            args.obstacles,
            5 if args.smoke else 39,
            args.step_kernel,
        )
        # --step-kernel profiles the step kernel's program, into its own file
        calls, name = 2 if args.smoke else 5, f"step_{args.approach}" + ("_step_kernel" if info["step_kernel"] else "")
    import jax

    jax.block_until_ready(run())  # warm-up, finished before the trace starts
    result = {
        "benchmark": "profile_step",
        **info,
        "machine": machine_info(),
        "calls": calls,
        **profile(run, calls, hlo, args.top),
    }
    print(
        f"{info['what']}, {info['approach']}, {info['envs']} envs: {result['wall_ms_per_call']:.1f} ms per call "
        f"(fusions summed over threads: {result['summed_ms_per_call']:.1f} ms)",
        file=sys.stderr,
    )
    for r in result["top"]:
        print(
            f"{r['ms_per_call']:9.2f} ms {r['count_per_call']:6.0f}x  {r['name'][:36]:36s} "
            f"{r.get('shape', '')[:28]:28s} {r.get('source', '')[:40]}",
            file=sys.stderr,
        )
    out = args.out or os.path.join(HERE, "results", f"profile_{name}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    write_json(out, result)
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
