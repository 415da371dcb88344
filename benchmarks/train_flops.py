"""FLOPs per drone-step of a training iteration, beside the same run's matmul ceiling.

The default trainer on movement vector I with the ``vector1_small`` recipe's
sizes (64 swarms x 29 members, 2 x 64 networks, 2 epochs): the networks'
matmul FLOPs per member drone-step, counted from their widths (the rollout's
policy forward, and per SGD epoch both networks' forward and backward). That
is a floor: the simulator, the losses and the activations come on top. XLA's
own ``cost_analysis`` cannot give the whole iteration's count (it counts each
loop body once, not once per trip). Then, in the same process, the rate of
float32 matmuls on this CPU: at the MLP's own shape (one minibatch's rows x 64
x 64) and one large square product (about the most this CPU's arithmetic
gives). The trainer's rate (its median drone-steps/s, without and with the
CPU kernels, times the networks' FLOPs per drone-step) is reported as a
fraction of both: how far the speed is from the arithmetic's limit.

    python benchmarks/train_flops.py            # about two minutes
    python benchmarks/train_flops.py --smoke    # seconds; checks the script runs

Writes benchmarks/results/train_flops.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def _median_seconds(fn, repeats: int) -> float:
    import jax

    jax.block_until_ready(fn())  # compiled and warm: no compile time in the figure
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_rate(rows: int, inner: int, cols: int, repeats: int) -> float:
    """float32 FLOP/s of ``[rows, inner] @ [inner, cols]``, jitted, median."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (rows, inner), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (inner, cols), jnp.float32)
    f = jax.jit(jnp.dot)
    return 2.0 * rows * inner * cols / _median_seconds(lambda: f(a, b), repeats)


def network_flops(cfg) -> dict:
    """Matmul FLOPs per member drone-step: the rollout's policy forward, and
    per SGD epoch both networks' forward and backward (the backward is two
    products per layer: the input's gradient and the weights', except the
    first layer's input gradient, which is not needed)."""
    spec = cfg.approach
    policy = (spec.obs_size, *cfg.policy_hidden_layer_sizes, spec.action_size)
    value = (spec.obs_size, *cfg.value_hidden_layer_sizes, 1)

    def forward(widths):
        return sum(2 * a * b for a, b in zip(widths[:-1], widths[1:]))

    def backward(widths):
        products = [2 * a * b for a, b in zip(widths[:-1], widths[1:])]
        return 2 * sum(products) - products[0]

    sgd = cfg.num_updates_per_batch * (forward(policy) + backward(policy) + forward(value) + backward(value))
    return {"rollout_policy_forward": forward(policy), "sgd": sgd, "total": forward(policy) + sgd}


def iteration(cfg):
    """A function running one compiled iteration (compiled here, not when timed)."""
    import functools

    import jax

    from jaxflock.learning.ppo import build_env_params, make_train

    trainer = make_train(cfg)
    params = build_env_params(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0), params)
    # the environments are an argument, as the trainer's host loop passes them: closed over,
    # they would be compile-time constants, another (and here a slower) program
    compiled = jax.jit(functools.partial(trainer.iterations, n=1)).lower(state, params).compile()
    holder = {"state": state}

    def run():
        holder["state"] = compiled(holder["state"], params)[0]
        return holder["state"]

    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "train_flops.json"))
    args = ap.parse_args(argv)
    from jaxflock.learning.ppo import PPOConfig
    from jaxflock.native import mlp_kernel, step_kernel
    from jaxflock.outputs import write_json
    from jaxflock.runtime import enable_compilation_cache, machine_info, quiet_cache_warnings

    quiet_cache_warnings()
    enable_compilation_cache()
    size = dict(num_envs=8, batch_size=8) if args.smoke else dict(num_envs=64, batch_size=32)
    repeats = 2 if args.smoke else args.repeats
    cfg = PPOConfig(approach="vector1", training_set="small", num_minibatches=4, **size)
    steps = cfg.drone_steps_per_iteration
    per_step = network_flops(cfg)
    flops = per_step["total"] * steps  # the networks' matmuls of one iteration
    seconds = _median_seconds(iteration(cfg), repeats)
    result = {
        "benchmark": "train_flops",
        "machine": machine_info(),
        "config": cfg.to_json(),
        "drone_steps_per_iteration": steps,
        "network_matmul_flops_per_drone_step": per_step,
        "iteration_seconds": seconds,
        "drone_steps_per_second": steps / seconds,
        "achieved_flops_per_second": flops / seconds,
    }
    if step_kernel.available() and mlp_kernel.available():
        seconds_k = _median_seconds(iteration(dataclasses.replace(cfg, step_kernel=True, sgd_kernel=True)), repeats)
        result.update(
            iteration_seconds_kernels=seconds_k,
            drone_steps_per_second_kernels=steps / seconds_k,
            achieved_flops_per_second_kernels=flops / seconds_k,
        )
    rows = 2048 if args.smoke else 38_400  # one minibatch's rows: 64 x 20 x 30
    big = 512 if args.smoke else 2048
    result["matmul_ceiling"] = {
        "mlp_layer_shape": [rows, 64, 64],
        "mlp_layer_flops_per_second": matmul_rate(rows, 64, 64, repeats),
        "square_shape": big,
        "square_flops_per_second": matmul_rate(big, big, big, repeats),
    }
    ceiling = result["matmul_ceiling"]
    for suffix in ("", "_kernels"):
        if f"achieved_flops_per_second{suffix}" in result:
            rate = result[f"achieved_flops_per_second{suffix}"]
            result[f"fraction_of_square_ceiling{suffix}"] = rate / ceiling["square_flops_per_second"]
            result[f"fraction_of_mlp_layer_rate{suffix}"] = rate / ceiling["mlp_layer_flops_per_second"]
    write_json(args.out, result)
    print(
        f"the networks' matmuls: {per_step['total'] / 1e3:.0f} kFLOP per drone-step; "
        f"{steps / seconds:,.0f} drone-steps/s = {flops / seconds / 1e9:.1f} GFLOP/s"
        + (
            f", with the kernels {result['drone_steps_per_second_kernels']:,.0f}/s = "
            f"{result['achieved_flops_per_second_kernels'] / 1e9:.1f} GFLOP/s"
            if "drone_steps_per_second_kernels" in result
            else ""
        )
        + f"; matmul ceiling here: {ceiling['square_flops_per_second'] / 1e9:.1f} GFLOP/s "
        f"({big}^2), {ceiling['mlp_layer_flops_per_second'] / 1e9:.1f} GFLOP/s at the MLP's shape"
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
