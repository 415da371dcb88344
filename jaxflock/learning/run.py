"""A training run on disk: progress line, ``metrics.csv``, the learning curve,
checkpoints and resuming. Used by ``jaxflock train`` and the notebooks."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import shutil
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from .. import checks
from ..outputs import RunLock, check_output_dir, listing_without_lock, write_json
from ..runtime import GracefulInterrupt, deferred_interrupt
from ..sim.rules import Rules
from ..sim.scene import MAX_TRAINING_SEED
from . import checkpoint, distributed
from .config import PPOConfig, config_json, record_defaults
from .logs import (
    CURVE_FILE,
    METRICS_FILE,
    MetricsLog,
    SeedTable,
    TensorBoardLog,
    check_progress_fn,
    plot_learning_curve,
    progress_line,
)
from .loop import device_mesh, drone_steps, fit, init_state, iteration_of, seed_state, stack_states
from .ppo import build_env_params, build_seed_params, make_train, policy_from_state


def is_run_dir(path: str) -> bool:
    """Whether ``path`` holds a jaxflock training run."""
    return any(os.path.exists(os.path.join(path, f)) for f in ("config.json", METRICS_FILE, checkpoint.CHECKPOINT_DIR))


def prepare_run_dir(out: str, resume: bool, overwrite: bool) -> None:
    checks.boolean("resume", resume)
    checks.boolean("overwrite", overwrite)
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
    progress_fn=None,
    tensorboard: str | None = None,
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

    ``progress_fn(step, metrics)`` (brax's convention) is called after every
    iteration, in order, with the member drone-steps so far and that
    iteration's row of ``out/metrics.csv`` as a dict of floats (a many-seed
    run: the metrics once per seed, ``mean_reward_seed3``). ``tensorboard``
    names a directory for TensorBoard event files of the same rows
    (tensorboardX).
    """
    progress_fn = check_progress_fn(progress_fn)
    check_memory(cfg, seeds)
    cfg = kernels_that_run(cfg)
    board = TensorBoardLog(tensorboard) if tensorboard is not None and distributed.is_primary() else None
    hooks = [f for f in (progress_fn, board) if f is not None]

    def report(step, metrics):
        for hook in hooks:
            hook(step, metrics)

    try:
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
                report,
            )
    finally:
        if board is not None:
            board.close()


def kernels_that_run(cfg: PPOConfig) -> PPOConfig:
    """``cfg`` with a CPU kernel that cannot be built here (no compiler) turned
    off, so that config.json records what ran, not what was asked for (the
    kernel's loader has said why on stderr); the SGD kernel asked for where it
    would not run (brax's trainer, widths it does not take) is refused in one line."""
    from ..native import mlp_kernel, step_kernel
    from .networks import kernel_fits

    if cfg.sgd_kernel and cfg.trainer != "jaxflock":
        raise ValueError(
            f"--sgd-kernel is for the per-drone trainer: approach {cfg.approach.name!r} trains through "
            "brax's own ppo.train, which never uses it"
        )
    if cfg.sgd_kernel and not mlp_kernel.available():
        cfg = dataclasses.replace(cfg, sgd_kernel=False)
    if cfg.sgd_kernel:
        widths = (
            (cfg.approach.obs_size, *cfg.policy_hidden_layer_sizes, 2 * cfg.approach.action_size),
            (cfg.approach.obs_size, *cfg.value_hidden_layer_sizes, 1),
        )
        if not kernel_fits(cfg.networks) or not all(mlp_kernel.fits(w) for w in widths):
            raise ValueError(
                "--sgd-kernel computes brax's SiLU MLPs with hidden widths that are multiples of 16 "
                f"(at most {mlp_kernel.MAX_WIDTH}), not {cfg.policy_hidden_layer_sizes} / "
                f"{cfg.value_hidden_layer_sizes}: leave it off or change --hidden"
            )
    if cfg.step_kernel and not step_kernel.available():
        cfg = dataclasses.replace(cfg, step_kernel=False)
    return cfg


def check_memory(cfg: PPOConfig, seeds: int = 1) -> None:
    """Refuse a run that will not fit in memory, before anything is written."""
    from ..sim.memory import check_train_fits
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
    if resume and not os.path.isdir(out):  # before anything is made: nothing to leave behind
        raise ValueError(f"--resume: {out!r} does not exist")
    made = _missing_dirs(out)  # out and the parents this run makes, deepest first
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
        for d in made:  # a run that wrote nothing takes the directories it made with it
            if os.path.isdir(d) and not os.listdir(d):
                os.rmdir(d)


def _missing_dirs(path: str) -> list[str]:
    """``path`` and those of its parents that do not exist yet, deepest first."""
    out, d = [], os.path.abspath(path)
    while not os.path.exists(d):
        out.append(d)
        parent = os.path.dirname(d)
        if parent == d:
            break
        d = parent
    return out


def _has_any_checkpoint(out: str) -> bool:
    subdirs = [os.path.join(out, n) for n in os.listdir(out) if os.path.isdir(os.path.join(out, n))]
    return any(checkpoint.has_checkpoint(d) for d in [out, *subdirs])


def _remove_new_entries(out: str, before: set) -> None:
    for name in set(listing_without_lock(out)) - before:
        target = os.path.join(out, name)
        shutil.rmtree(target, ignore_errors=True) if os.path.isdir(target) else os.remove(target)


def _train(
    cfg,
    out,
    resume,
    checkpoint_every,
    quiet,
    stream,
    min_interval,
    overwrite,
    interrupt,
    seeds=1,
    lock=None,
    report=None,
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
        from .central import train_central

        return train_central(cfg, out, quiet=quiet, stream=stream, interrupt=interrupt, report=report)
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
    if resume and cfg.num_iterations <= start_it:
        done = start_it * cfg.drone_steps_per_iteration
        raise ValueError(
            f"--resume: {out!r} has trained {done:,} drone-steps already ({start_it} iterations); "
            f"--steps {cfg.num_timesteps:,} adds none: give more"
        )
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
        for i in range(n) if primary and report is not None else ():
            row = combined.row(rows_by_seed, i) if many else rows_by_seed[0][i]
            report(row["drone_steps"], row)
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
    saved = dict(saved, rules=Rules.from_record(saved.get("rules")).record)  # an old record's rules, read as they ran
    mine = config_json(cfg)
    # a field missing on either side is at its default (PPOConfig.to_json leaves some out when off)
    defaults = record_defaults()
    diff = []
    for k in sorted((set(mine) | set(saved)) - {"num_timesteps"}):
        old, new = saved.get(k, defaults.get(k)), mine.get(k, defaults.get(k))
        if old != new and not (isinstance(new, tuple) and list(new) == old):
            diff.append(f"{k} was {old!r}, now {new!r}")
    if diff:
        raise ValueError(f"cannot resume {run_dir!r} with a different configuration: {'; '.join(diff)}")
