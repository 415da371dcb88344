"""``jaxflock train``: one of the paper's learning approaches with PPO (SPEC 6)."""

from __future__ import annotations

import dataclasses
import os
import sys

import jax

from ..learning import distributed
from ..learning.networks import MLPNetworks
from ..learning.ppo import PPOConfig
from ..learning.run import train
from ..results.experiment import load_experiment
from .args import HYPERPARAMETER_FLAGS, CliError, rules_of

PPO_FLAGS = (
    "approach",
    "training_set",
    "num_timesteps",
    "num_envs",
    "seed",
    "random_fields",
    *HYPERPARAMETER_FLAGS,
    "sgd_kernel",
    "step_kernel",
    "minibatch_unit",
    "observation_statistics",
)


def train_config(args) -> PPOConfig:
    """The PPOConfig of ``jaxflock train``: the experiment file's (if any),
    then every flag given on the command line."""
    changes = {k: getattr(args, k) for k in PPO_FLAGS if getattr(args, k) is not None}
    exp = load_experiment(args.config) if args.config is not None else None
    if args.rules is not None or args.update is not None:
        changes["rules"] = rules_of(args, exp.ppo.rules if exp is not None else None)  # over the recipe's
    if args.no_random_starts:
        changes["random_starts"] = False
    if args.hidden is not None:
        changes["policy_hidden_layer_sizes"] = changes["value_hidden_layer_sizes"] = args.hidden
    net = dict(parametrisation=args.parametrisation, initial_std=args.initial_std)
    net.update(policy_hidden=args.hidden, value_hidden=args.hidden)
    net = {k: v for k, v in net.items() if v is not None}
    if net:  # the flags change the recipe's network (an experiment file's is an MLPNetworks), keeping the rest
        base = exp.ppo.networks if exp is not None else MLPNetworks()
        try:
            changes["network_factory"] = dataclasses.replace(base, **net)
        except ValueError as err:
            raise CliError(str(err)) from None
    if exp is not None:
        if args.out is None:
            args.out = os.path.join("runs", exp.name)
        return dataclasses.replace(exp.ppo, **changes)
    if args.approach is None:
        raise CliError("give --approach (or --config FILE)")
    if args.out is None:
        raise CliError("give --out RUN_DIR")
    return PPOConfig(**changes)


def join_processes(args) -> bool:
    """Start the multi-process runtime the flags or JAX's variables ask for
    (before any other JAX work); False for a one-process run."""
    flags = distributed.DistributedConfig(args.coordinator, args.num_processes, args.process_id, auto=args.distributed)
    try:
        config = flags if flags.requested else distributed.from_environment()
        return distributed.initialize(config, log=lambda line: print(f"jaxflock: {line}", file=sys.stderr, flush=True))
    except distributed.DistributedError as err:
        raise CliError(str(err)) from None


def run(args) -> int:
    multi = join_processes(args)
    cfg = train_config(args)
    if args.resume and args.overwrite:
        raise CliError("give --resume or --overwrite, not both")
    result = train(
        cfg,
        args.out,
        resume=args.resume,
        checkpoint_every=args.checkpoint_every,
        quiet=args.quiet,
        overwrite=args.overwrite,
        seeds=args.seeds,
        tensorboard=args.tensorboard,
    )
    if multi and jax.process_index() > 0:
        print(f"process {jax.process_index()} of {jax.process_count()}: done ({args.out} is written by process 0)")
        return 0
    if args.seeds > 1:
        print(
            f"trained {cfg.approach} on set {cfg.training_set}, {args.seeds} seeds in one program: "
            f"{result['drone_steps']:,} drone-steps in {result['seconds']:.0f}s; wrote {args.out}/metrics.csv "
            f"(a column per seed), learning_curve.png and one run per seed"
        )
        print(f"evaluate them with: jaxflock evaluate {' '.join(result['runs'])}")
        return 0
    print(
        f"trained {cfg.approach} on set {cfg.training_set}: {result['drone_steps']:,} drone-steps in "
        f"{result['seconds']:.0f}s; wrote {args.out}/metrics.csv, learning_curve.png and checkpoints/"
    )
    print(f"run it with: jaxflock simulate --policy {args.out}")
    return 0
