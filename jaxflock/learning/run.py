"""A training run on disk: progress line, ``metrics.csv``, the learning curve,
checkpoints and resuming. Used by ``jaxflock train`` and the notebooks."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import math
import os
import shutil
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..outputs import RunLock, atomic_file, atomic_path, check_output_dir, listing_without_lock, write_json
from ..runtime import GracefulInterrupt, deferred_interrupt
from ..scene import MAX_TRAINING_SEED
from . import checkpoint, distributed
from .config import PPOConfig
from .loop import device_mesh, drone_steps, fit, init_state, iteration_of, seed_state, stack_states
from .ppo import build_env_params, build_seed_params, make_train, policy_from_state

METRICS_FILE = "metrics.csv"
CURVE_FILE = "learning_curve.png"


def _fmt_seconds(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def progress_line(row: dict, total: int, seeds: int = 1) -> str:
    which = f" x {seeds} seeds" if seeds > 1 else ""
    mean = " (mean of seeds)" if seeds > 1 else ""
    return (
        f"steps {row['drone_steps']:,}/{total:,}{which} | {row['drone_steps_per_s']:,.0f} drone-steps/s | "
        f"mean reward {row['mean_reward']:.2f}{mean} | alive {row['alive_fraction']:.2f} | "
        f"left {_fmt_seconds(row['seconds_left'])}"
    )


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
    return any(os.path.exists(os.path.join(path, f)) for f in ("config.json", METRICS_FILE, checkpoint.CHECKPOINT_DIR))


def prepare_run_dir(out: str, resume: bool, overwrite: bool) -> None:
    """Check ``out`` before training: a new run into a non-empty directory is
    refused unless ``overwrite`` (which empties a run directory) or ``resume``."""
    check_output_dir(out)
    exists = os.path.isdir(out)
    busy = exists and bool(listing_without_lock(out))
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
        for name in listing_without_lock(out):
            target = os.path.join(out, name)
            shutil.rmtree(target) if os.path.isdir(target) and not os.path.islink(target) else os.remove(target)


def _primary_agrees(ok: bool) -> bool:
    """Process 0's ``ok`` on every process (itself in a one-process run)."""
    return bool(distributed.from_primary(np.asarray(ok, np.int32))) if distributed.multi_process() else ok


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
    spec = cfg.approach
    return dict(cfg.to_json(), trainer=trainer, obs_size=spec.obs_size, action_size=spec.action_size)


def train(
    cfg: PPOConfig,
    out: str,
    resume: bool = False,
    checkpoint_every: int = 10,
    quiet: bool = False,
    stream=None,
    min_interval: float = 2.0,
    overwrite: bool = False,
    seeds: int = 1,
) -> dict:
    """Train ``cfg`` into ``out``; returns a summary dict.

    With ``resume`` the latest checkpoint in ``out`` is restored (its saved
    configuration must match ``cfg`` except for ``num_timesteps``) and
    training goes on exactly as if it had not stopped; ``metrics.csv`` is cut
    back to the restored iteration. A new run into a non-empty directory is
    refused unless ``overwrite``. An interrupt (Ctrl-C) never cuts a
    checkpoint save short, so the run stays resumable.

    With ``seeds`` S > 1, seeds ``cfg.seed .. cfg.seed + S - 1`` train side by
    side in one program (``jax.vmap`` of the training function) into
    ``out/seed_<s>/`` (each a run directory of its own); ``out/metrics.csv``
    has every metric once per seed and ``out/learning_curve.png`` shows their
    mean and spread. ``checkpoint_every`` iterations run per host call.
    """
    check_memory(cfg, seeds)
    cfg = kernels_that_run(cfg)
    with GracefulInterrupt() as interrupt, _writing(out, resume) as lock:
        return _train(
            cfg,
            out,
            resume,
            checkpoint_every,
            quiet,
            stream or sys.stderr,
            min_interval,
            overwrite,
            interrupt,
            seeds,
            lock,
        )


def kernels_that_run(cfg: PPOConfig) -> PPOConfig:
    """``cfg`` with a CPU kernel that cannot be built here (no compiler) turned
    off, so that config.json records what ran, not what was asked for (the
    kernel's loader has said why on stderr)."""
    from .. import step_kernel
    from . import mlp_kernel

    if cfg.sgd_kernel and not mlp_kernel.available():
        cfg = dataclasses.replace(cfg, sgd_kernel=False)
    if cfg.step_kernel and not step_kernel.available():
        cfg = dataclasses.replace(cfg, step_kernel=False)
    return cfg


def check_memory(cfg: PPOConfig, seeds: int = 1) -> None:
    """Refuse a run that will not fit in memory, before anything is written."""
    from ..memory import check_train_fits
    from .training_sets import TRAINING_SETS

    rows = cfg.unrolls_per_iteration * cfg.unroll_length * cfg.num_envs * cfg.n_drones
    check_train_fits(
        cfg.num_envs * seeds,
        cfg.n_drones,
        max(TRAINING_SETS[cfg.training_set]),
        rows * seeds,
        cfg.approach.obs_size,
        cfg.approach.action_size,
    )


@contextlib.contextmanager
def _writing(out: str, resume: bool):
    """Hold ``out``'s :class:`~jaxflock.outputs.RunLock` (process 0 only; the
    others write nothing); a new run that fails before its first checkpoint
    takes what it wrote with it, so no half-made run directory stays behind."""
    if not distributed.is_primary():
        yield None
        return
    check_output_dir(out)
    created = not os.path.exists(out)
    os.makedirs(out, exist_ok=True)
    try:
        with RunLock(out) as lock:
            before = set(listing_without_lock(out))
            try:
                yield lock
            except BaseException:
                if not resume and not _has_any_checkpoint(out):
                    _remove_new_entries(out, before)
                raise
    finally:
        if created and os.path.isdir(out) and not os.listdir(out):
            os.rmdir(out)


def _has_any_checkpoint(out: str) -> bool:
    subdirs = [os.path.join(out, n) for n in os.listdir(out) if os.path.isdir(os.path.join(out, n))]
    return any(checkpoint.has_checkpoint(d) for d in [out, *subdirs])


def _remove_new_entries(out: str, before: set) -> None:
    for name in set(listing_without_lock(out)) - before:
        target = os.path.join(out, name)
        shutil.rmtree(target, ignore_errors=True) if os.path.isdir(target) else os.remove(target)


def _train(
    cfg, out, resume, checkpoint_every, quiet, stream, min_interval, overwrite, interrupt, seeds=1, lock=None
) -> dict:
    central = cfg.trainer == "brax"
    if central and resume:
        raise ValueError(
            f"--resume is not available for {cfg.approach.name!r}: it trains through brax's own "
            "ppo.train, which restarts from scratch; train it again with more --steps"
        )
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be a positive integer, got {seeds!r}")
    if seeds > 1 and central:
        raise ValueError(
            f"--seeds is not available for {cfg.approach.name!r} (brax's ppo.train trains one seed per call)"
        )
    if cfg.seed + seeds - 1 > MAX_TRAINING_SEED:
        raise ValueError(
            f"seeds {cfg.seed}..{cfg.seed + seeds - 1} reach past {MAX_TRAINING_SEED} "
            "(larger keys belong to the evaluation suites)"
        )
    processes = jax.process_count()
    if processes > 1 and (central or seeds > 1):
        raise ValueError(
            f"a {processes}-process run trains one seed of a decentralised approach; "
            f"{'central trains through brax ppo.train' if central else '--seeds'} "
            "runs in one process"
        )
    primary = distributed.is_primary()
    cfgs = [dataclasses.replace(cfg, seed=cfg.seed + k) for k in range(seeds)]
    dirs = [out] if seeds == 1 else [os.path.join(out, f"seed_{c.seed}") for c in cfgs]
    many = seeds > 1
    # Only process 0 prepares the run directory; the others learn its verdict from it,
    # so a refused directory stops every process instead of leaving them waiting.
    # Checkpoints go through orbax, whose saves and restores are collective: every
    # process takes part (the run directory must be on a file system all of them see),
    # process 0 writes the files.
    refusal = None
    if primary:
        try:
            prepare_run_dir(out, resume, overwrite)
            os.makedirs(out, exist_ok=True)
            if many:  # out holds one run directory per seed
                for d in dirs:
                    prepare_run_dir(d, resume, overwrite)
                    os.makedirs(d, exist_ok=True)
        except ValueError as err:
            refusal = str(err)
    if not _primary_agrees(refusal is None):
        raise ValueError(refusal or "process 0 refused the run directory (its output says why)")
    if resume:
        for c, d in zip(cfgs, dirs):
            check_resumable(c, d)
    if central:
        return train_central(cfg, out, quiet=quiet, stream=stream, interrupt=interrupt)
    train_fn = make_train(cfg)
    mesh = device_mesh()
    if cfg.num_envs % mesh.size:
        raise ValueError(f"num_envs={cfg.num_envs} must be a multiple of the {mesh.size} devices it is sharded over")
    env_params = build_seed_params(cfgs) if many else build_env_params(cfg)
    keys = jnp.stack([jax.random.PRNGKey(c.seed) for c in cfgs]) if many else jax.random.PRNGKey(cfg.seed)
    state = init_state(train_fn, keys, env_params, mesh, seeds=many)
    if resume:
        restored = []
        for k, (c, d) in enumerate(zip(cfgs, dirs)):
            restored.append(checkpoint.restore_train_state(d, seed_state(state, k) if many else state))
        state = stack_states(restored) if many else restored[0]
        steps = {iteration_of(s) for s in restored}
        if len(steps) != 1:
            raise ValueError(f"cannot resume {out!r}: its seeds stopped at different iterations {sorted(steps)}")
    start_it = iteration_of(state)
    logs, combined = [], None
    managers = [checkpoint.manager(d) for d in dirs]
    if primary:
        logs = [MetricsLog(os.path.join(d, METRICS_FILE), resume, start_it if resume else None) for d in dirs]
        combined = (
            SeedTable(os.path.join(out, METRICS_FILE), [c.seed for c in cfgs], resume, start_it) if many else None
        )
        for c, d in zip(cfgs, dirs):
            write_json(os.path.join(d, "config.json"), config_json(c))
    total = cfg.num_iterations * cfg.drone_steps_per_iteration
    last_print = [-math.inf]
    t_start = time.perf_counter()
    elapsed = [0.0]

    def on_chunk(st, metrics, seconds, n):
        elapsed[0] += seconds
        it = iteration_of(st)
        rate = n * cfg.drone_steps_per_iteration * seeds / seconds if seconds > 0 else 0.0
        per_it = elapsed[0] / max(it - start_it, 1)
        rows_by_seed = []
        for k in range(seeds):
            rows = []
            for i in range(n):
                row_it = it - n + 1 + i
                m = {name: float(np.asarray(v)[k, i] if many else np.asarray(v)[i]) for name, v in metrics.items()}
                rows.append(
                    {
                        "iteration": row_it,
                        "drone_steps": row_it * cfg.drone_steps_per_iteration,
                        "seconds": elapsed[0],
                        "drone_steps_per_s": rate,
                        "seconds_left": per_it * (cfg.num_iterations - it),
                        **m,
                    }
                )
            rows_by_seed.append(rows)
            for row in rows if primary else ():
                logs[k].write(row)
        if combined is not None:
            combined.write(rows_by_seed)
        last = it >= cfg.num_iterations
        if it % checkpoint_every == 0 or last:
            host = distributed.to_host(st)  # every process: gathering is a collective
            for k, (c, d, mgr) in enumerate(zip(cfgs, dirs, managers)):
                one = seed_state(host, k) if many else host
                pol = policy_from_state(c, one)
                checkpoint.save(d, it, config_json(c), pol.normalizer, pol.policy_params, train_state=one, mgr=mgr)
        if primary and not quiet and (last or elapsed[0] - last_print[0] >= min_interval):
            last_print[0] = elapsed[0]
            row = dict(rows_by_seed[0][-1])
            row["mean_reward"] = float(np.mean([r[-1]["mean_reward"] for r in rows_by_seed]))
            row["alive_fraction"] = float(np.mean([r[-1]["alive_fraction"] for r in rows_by_seed]))
            stream.write(progress_line(row, total, seeds) + "\n")
            stream.flush()
        interrupt.check()  # a safe point: this chunk is logged and its checkpoint (if due) complete

    try:
        state = fit(train_fn, state, env_params, chunk=checkpoint_every, mesh=mesh, seeds=many, on_chunk=on_chunk)
    finally:
        with deferred_interrupt():
            for mgr in managers:
                mgr.close()
    for c, d in zip(cfgs, dirs) if primary else ():
        plot_learning_curve(
            os.path.join(d, METRICS_FILE),
            os.path.join(d, CURVE_FILE),
            f"{c.approach.name}, set {c.training_set}, seed {c.seed}",
        )
    if combined is not None:
        combined.plot(os.path.join(out, CURVE_FILE), f"{cfg.approach.name}, set {cfg.training_set}, {seeds} seeds")
    return {
        "out": out,
        "runs": dirs,
        "iterations": iteration_of(state),
        "processes": processes,
        "drone_steps": drone_steps(cfg, state) * seeds,
        "seconds": time.perf_counter() - t_start,
    }


def check_resumable(cfg: PPOConfig, run_dir: str) -> None:
    """Refuse, in one line, to resume ``run_dir`` with a configuration other
    than its own (``num_timesteps`` may grow)."""
    saved, _ = checkpoint.load_config(run_dir)
    mine = config_json(cfg)
    # a field missing on either side is at its default (PPOConfig.to_json leaves some out when off)
    defaults = {f.name: f.default for f in dataclasses.fields(PPOConfig)}
    defaults.update(reward="spec5", truncation="spec5")
    diff = []
    for k in sorted((set(mine) | set(saved)) - {"num_timesteps"}):
        old, new = saved.get(k, defaults.get(k)), mine.get(k, defaults.get(k))
        if old != new and not (isinstance(new, tuple) and list(new) == old):
            diff.append(f"{k} was {old!r}, now {new!r}")
    if diff:
        raise ValueError(f"cannot resume {run_dir!r} with a different configuration: {'; '.join(diff)}")


class SeedTable:
    """``metrics.csv`` of a many-seed run: one row per iteration, the shared
    columns once and every metric once per seed (``mean_reward_seed3``)."""

    SHARED = ("iteration", "drone_steps", "seconds", "drone_steps_per_s", "seconds_left")

    def __init__(self, path: str, seeds: list[int], resume: bool, resume_iteration: int):
        self.seeds = seeds
        self.log = MetricsLog(path, resume, resume_iteration if resume else None)

    def write(self, rows_by_seed: list[list[dict]]):
        for i in range(len(rows_by_seed[0])):
            row = {k: rows_by_seed[0][i][k] for k in self.SHARED}
            for s, rows in zip(self.seeds, rows_by_seed):
                row.update({f"{k}_seed{s}": v for k, v in rows[i].items() if k not in self.SHARED})
            self.log.write(row)

    def plot(self, out_png: str, title: str):
        from ..viz import plot_seed_curves

        with open(self.log.path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        if not rows:
            return
        x = np.array([float(r["drone_steps"]) for r in rows])
        reward = np.array([[float(r[f"mean_reward_seed{s}"]) for s in self.seeds] for r in rows])
        alive = np.array([[float(r[f"alive_fraction_seed{s}"]) for s in self.seeds] for r in rows])
        with atomic_path(out_png) as tmp:
            plot_seed_curves(x, reward, alive, tmp, title)


def train_central(
    cfg: PPOConfig, out: str, quiet: bool = False, stream=None, interrupt: GracefulInterrupt | None = None
) -> dict:
    """The centralised approach through ``brax.training.agents.ppo.train``."""
    from brax.training.agents.ppo import train as brax_ppo

    from .brax_central_env import CentralFlockEnv
    from .training_sets import build_slot_params, plan_slots

    stream = stream or sys.stderr
    plan = plan_slots(cfg.training_set, max(cfg.num_envs, 21), cfg.seed, cfg.random_fields)
    pool = build_slot_params(plan, cfg.n_drones, step_kernel=cfg.step_kernel, rules=cfg.rules)
    env = CentralFlockEnv(pool, cfg.rl_config())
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
