"""A training run on disk: progress line, ``metrics.csv``, the learning curve,
checkpoints and resuming. Used by ``jaxflock train`` and the notebooks."""

from __future__ import annotations

import csv
import functools
import math
import os
import shutil
import sys
import time

import jax
import numpy as np

from .. import approaches
from ..outputs import atomic_file, atomic_path, check_output_dir, write_json
from ..runtime import GracefulInterrupt, deferred_interrupt
from . import checkpoint
from .ppo import PPOConfig, Trainer

METRICS_FILE = "metrics.csv"
CURVE_FILE = "learning_curve.png"


def _fmt_seconds(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def progress_line(row: dict, total: int) -> str:
    return (f"steps {row['drone_steps']:,}/{total:,} | {row['drone_steps_per_s']:,.0f} drone-steps/s | "
            f"mean reward {row['mean_reward']:.2f} | alive {row['alive_fraction']:.2f} | "
            f"left {_fmt_seconds(row['seconds_left'])}")


class MetricsLog:
    """Appends rows to ``metrics.csv`` (the header from the first row).

    On resume, rows past ``resume_iteration`` (logged after the checkpoint
    that is resumed, so about to be logged again) are dropped first.
    """

    def __init__(self, path: str, resume: bool, resume_iteration: int | None = None):
        self.path = path
        self.fields: list[str] | None = None
        if resume and os.path.exists(path):
            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
            self.fields = rows[0] if rows else None
            if self.fields and resume_iteration is not None and "iteration" in self.fields:
                col = self.fields.index("iteration")
                kept = [r for r in rows[1:] if len(r) > col and _as_int(r[col]) <= resume_iteration]
                with atomic_file(path, newline="") as fh:
                    csv.writer(fh).writerows([self.fields] + kept)
        elif os.path.exists(path):
            os.remove(path)

    def write(self, row: dict):
        if self.fields is None:
            self.fields = list(row)
            with open(self.path, "w", newline="") as fh:
                csv.writer(fh).writerow(self.fields)
        with open(self.path, "a", newline="") as fh:
            csv.writer(fh).writerow([row.get(k, "") for k in self.fields])


def _as_int(text: str) -> float:
    try:
        return int(float(text))
    except ValueError:
        return math.inf


def is_run_dir(path: str) -> bool:
    """Whether ``path`` holds a jaxflock training run."""
    return any(os.path.exists(os.path.join(path, f)) for f in ("config.json", METRICS_FILE,
                                                                 checkpoint.CHECKPOINT_DIR))


def prepare_run_dir(out: str, resume: bool, overwrite: bool) -> None:
    """Check ``out`` before training: a new run into a non-empty directory is
    refused unless ``overwrite`` (which empties a run directory) or ``resume``."""
    check_output_dir(out)
    exists = os.path.isdir(out)
    busy = exists and bool(os.listdir(out))
    if resume:
        if not exists:
            raise ValueError(f"--resume: {out!r} does not exist")
        if not is_run_dir(out):
            raise ValueError(f"--resume: {out!r} is not a training run directory")
        checkpoint.remove_partial_saves(out)
        return
    if busy and not overwrite:
        raise ValueError(f"{out!r} is not empty: pass --resume to continue that run or --overwrite to replace it")
    if busy:
        if not is_run_dir(out):
            raise ValueError(f"--overwrite: {out!r} is not a training run directory; refusing to empty it")
        for name in os.listdir(out):
            target = os.path.join(out, name)
            shutil.rmtree(target) if os.path.isdir(target) and not os.path.islink(target) else os.remove(target)


def plot_learning_curve(metrics_csv: str, out_png: str, title: str = ""):
    from ..viz import plot_learning_curve as plot

    with open(metrics_csv) as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return
    x = np.array([float(r["drone_steps"]) for r in rows])
    y = np.array([float(r["mean_reward"]) for r in rows])
    alive = np.array([float(r["alive_fraction"]) for r in rows])
    with atomic_path(out_png) as tmp:
        plot(x, y, alive, tmp, title)


def config_json(cfg: PPOConfig, trainer: str = "jaxflock") -> dict:
    spec = approaches.get(cfg.approach)
    return dict(cfg.to_json(), trainer=trainer, obs_size=spec.obs_size, action_size=spec.action_size)


def train(cfg: PPOConfig, out: str, resume: bool = False, checkpoint_every: int = 10, quiet: bool = False,
          stream=None, min_interval: float = 2.0, overwrite: bool = False) -> dict:
    """Train ``cfg`` into ``out``; returns a summary dict.

    With ``resume`` the latest checkpoint in ``out`` is restored (its saved
    configuration must match ``cfg`` except for ``num_timesteps``) and
    training goes on exactly as if it had not stopped; ``metrics.csv`` is cut
    back to the restored iteration. A new run into a non-empty directory is
    refused unless ``overwrite``. An interrupt (Ctrl-C) never cuts a
    checkpoint save short, so the run stays resumable.
    """
    with GracefulInterrupt() as interrupt:
        return _train(cfg, out, resume, checkpoint_every, quiet, stream or sys.stderr, min_interval, overwrite,
                      interrupt)


def _train(cfg, out, resume, checkpoint_every, quiet, stream, min_interval, overwrite, interrupt) -> dict:
    if cfg.approach == "central" and resume:
        raise ValueError("--resume is not available for 'central': it trains through brax's own ppo.train, "
                         "which restarts from scratch; train it again with more --steps")
    prepare_run_dir(out, resume, overwrite)
    os.makedirs(out, exist_ok=True)
    if cfg.approach == "central":
        return train_central(cfg, out, quiet=quiet, stream=stream, interrupt=interrupt)
    trainer = Trainer(cfg)
    state = trainer.init()
    if resume:
        saved, _ = checkpoint.load_config(out)
        mine = config_json(cfg)
        diff = {k: (saved.get(k), v) for k, v in mine.items() if k != "num_timesteps" and saved.get(k) != v
                and not (isinstance(v, tuple) and list(v) == saved.get(k))}
        if diff:
            raise ValueError(f"cannot resume {out!r} with a different configuration: {diff}")
        state = checkpoint.restore_train_state(out, state)
    log = MetricsLog(os.path.join(out, METRICS_FILE), resume, int(state.iteration) if resume else None)
    mgr = checkpoint.manager(out)
    total = cfg.num_iterations * cfg.drone_steps_per_iteration
    last_print = [-math.inf]
    write_json(os.path.join(out, "config.json"), config_json(cfg))

    def save(st):
        from .ppo import policy_from_state

        pol = policy_from_state(cfg, st)
        checkpoint.save(out, int(st.iteration), config_json(cfg), pol.normalizer, pol.policy_params,
                        train_state=jax.device_get(st), mgr=mgr)

    def on_iteration(st, row):
        log.write(row)
        last = row["iteration"] >= cfg.num_iterations
        if row["iteration"] % checkpoint_every == 0 or last:
            save(st)
        if not quiet and (last or row["seconds"] - last_print[0] >= min_interval):
            last_print[0] = row["seconds"]
            stream.write(progress_line(row, total) + "\n")
            stream.flush()
        interrupt.check()  # a safe point: this iteration is logged and its checkpoint (if due) complete

    t0 = time.perf_counter()
    try:
        state = trainer.train(state, on_iteration=on_iteration)
    finally:
        with deferred_interrupt():
            mgr.close()
    plot_learning_curve(os.path.join(out, METRICS_FILE), os.path.join(out, CURVE_FILE),
                        f"{cfg.approach}, set {cfg.training_set}")
    return {"out": out, "iterations": int(state.iteration), "drone_steps": int(state.env_steps),
            "seconds": time.perf_counter() - t0}


def train_central(cfg: PPOConfig, out: str, quiet: bool = False, stream=None,
                  interrupt: GracefulInterrupt | None = None) -> dict:
    """The centralised approach through ``brax.training.agents.ppo.train``."""
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as brax_ppo

    from .brax_env import CentralFlockEnv
    from .rl_env import RLConfig
    from .training_sets import build_slot_params, plan_slots

    stream = stream or sys.stderr
    plan = plan_slots(cfg.training_set, max(cfg.num_envs, 21), cfg.seed, cfg.random_fields)
    pool = build_slot_params(plan, cfg.n_drones)
    env = CentralFlockEnv(pool, RLConfig(approach="central", random_starts=cfg.random_starts,
                                         episode_length=cfg.episode_length, reward_scaling=cfg.reward_scaling))
    members = cfg.n_drones - 1
    env_steps = max(1, cfg.num_timesteps // members)  # --steps counts member drone-steps, as for the others
    log = MetricsLog(os.path.join(out, METRICS_FILE), resume=False)
    t0 = time.perf_counter()

    def progress(step, metrics):
        elapsed = time.perf_counter() - t0
        reward = float(metrics.get("eval/episode_reward", float("nan")))
        length = max(float(metrics.get("eval/avg_episode_length", 1.0)), 1.0)
        alive = float(metrics.get("eval/episode_alive_fraction", float("nan"))) / length
        row = {"iteration": step, "drone_steps": int(step) * members, "seconds": elapsed,
               "drone_steps_per_s": int(step) * members / elapsed if elapsed > 0 else 0.0,
               "seconds_left": elapsed / max(step, 1) * (env_steps - step),
               "mean_reward": reward / length / cfg.reward_scaling, "alive_fraction": alive}
        log.write(row)
        if not quiet:
            stream.write(progress_line(row, env_steps * members) + "\n")
            stream.flush()
        if interrupt is not None:
            interrupt.check()

    network_factory = functools.partial(ppo_networks.make_ppo_networks,
                                        policy_hidden_layer_sizes=cfg.policy_hidden_layer_sizes,
                                        value_hidden_layer_sizes=cfg.value_hidden_layer_sizes)
    _, params, _ = brax_ppo.train(
        env, num_timesteps=env_steps, episode_length=cfg.episode_length, num_envs=cfg.num_envs,
        unroll_length=cfg.unroll_length, batch_size=cfg.batch_size, num_minibatches=cfg.num_minibatches,
        num_updates_per_batch=cfg.num_updates_per_batch, learning_rate=cfg.learning_rate,
        entropy_cost=cfg.entropy_cost, discounting=cfg.discounting, gae_lambda=cfg.gae_lambda,
        clipping_epsilon=cfg.clipping_epsilon, normalize_observations=cfg.normalize_observations,
        reward_scaling=1.0, max_grad_norm=cfg.max_grad_norm, num_evals=16, num_eval_envs=8,
        network_factory=network_factory, progress_fn=progress, seed=cfg.seed)
    normalizer, policy_params = params[0], params[1]
    config = config_json(cfg, trainer="brax")
    write_json(os.path.join(out, "config.json"), config)
    checkpoint.save(out, env_steps, config, jax.device_get(normalizer), jax.device_get(policy_params))
    plot_learning_curve(os.path.join(out, METRICS_FILE), os.path.join(out, CURVE_FILE),
                        f"central (brax ppo.train), set {cfg.training_set}")
    return {"out": out, "drone_steps": env_steps * members, "seconds": time.perf_counter() - t0}
