"""Training the centralised approach through brax's own ``ppo.train``."""

from __future__ import annotations

import os
import sys
import time

import jax

from ..outputs import write_json
from ..runtime import GracefulInterrupt
from . import checkpoint
from .config import PPOConfig, config_json
from .logs import CURVE_FILE, METRICS_FILE, MetricsLog, plot_learning_curve, progress_line


def train_central(
    cfg: PPOConfig, out: str, quiet: bool = False, stream=None, interrupt: GracefulInterrupt | None = None, report=None
) -> dict:
    """The centralised approach through ``brax.training.agents.ppo.train``."""
    from brax.training.agents.ppo import train as brax_ppo

    from .brax_central_env import CentralFlockEnv
    from .training_sets import build_slot_params, plan_slots

    stream = stream or sys.stderr
    plan = plan_slots(cfg.training_set, max(cfg.num_envs, 21), cfg.seed, cfg.random_fields)
    pool = build_slot_params(plan, cfg.n_drones, step_kernel=cfg.step_kernel, rules=cfg.rules)
    env = CentralFlockEnv(pool, cfg.task, reward_scaling=cfg.reward_scaling)
    members = cfg.n_drones - 1
    env_steps = max(1, cfg.num_timesteps // members)  # --steps counts member drone-steps, as for the others
    log = MetricsLog(os.path.join(out, METRICS_FILE), resume=False)
    t0 = time.perf_counter()

    def progress(step, metrics):
        elapsed = time.perf_counter() - t0
        reward = float(metrics.get("eval/episode_reward", float("nan")))
        length = max(float(metrics.get("eval/avg_episode_length", 1.0)), 1.0)
        alive = float(metrics.get("eval/episode_alive_fraction", float("nan"))) / length
        row = {
            "iteration": step,
            "drone_steps": int(step) * members,
            "seconds": elapsed,
            "drone_steps_per_s": int(step) * members / elapsed if elapsed > 0 else 0.0,
            "seconds_left": elapsed / max(step, 1) * (env_steps - step),
            "mean_reward": reward / length / cfg.reward_scaling,
            "alive_fraction": alive,
        }
        log.write(row)
        if report is not None:
            report(row["drone_steps"], row)
        if not quiet:
            stream.write(progress_line(row, env_steps * members) + "\n")
            stream.flush()
        if interrupt is not None:
            interrupt.check()

    network_factory = cfg.networks
    _, params, _ = brax_ppo.train(
        env,
        num_timesteps=env_steps,
        episode_length=cfg.episode_length,
        num_envs=cfg.num_envs,
        unroll_length=cfg.unroll_length,
        batch_size=cfg.batch_size,
        num_minibatches=cfg.num_minibatches,
        num_updates_per_batch=cfg.num_updates_per_batch,
        learning_rate=cfg.learning_rate,
        entropy_cost=cfg.entropy_cost,
        discounting=cfg.discounting,
        gae_lambda=cfg.gae_lambda,
        clipping_epsilon=cfg.clipping_epsilon,
        normalize_observations=cfg.normalize_observations,
        reward_scaling=1.0,
        max_grad_norm=cfg.max_grad_norm,
        num_evals=16,
        num_eval_envs=8,
        network_factory=network_factory,
        progress_fn=progress,
        seed=cfg.seed,
    )
    normalizer, policy_params = params[0], params[1]
    config = config_json(cfg, trainer="brax")
    write_json(os.path.join(out, "config.json"), config)
    checkpoint.save(out, env_steps, config, jax.device_get(normalizer), jax.device_get(policy_params))
    plot_learning_curve(
        os.path.join(out, METRICS_FILE),
        os.path.join(out, CURVE_FILE),
        f"{cfg.approach.name} (brax ppo.train), set {cfg.training_set}",
    )
    return {"out": out, "drone_steps": env_steps * members, "seconds": time.perf_counter() - t0}
