"""The ``jaxflock`` argument parser: every command, flag and help line."""

from __future__ import annotations

import argparse

from .. import checks
from .args import (
    HYPERPARAMETER_FLAGS,
    STEP_KERNEL_HELP,
    Parser,
    add_kernel_args,
    add_policy_args,
    add_rules_args,
    add_scene_args,
    drone_steps,
    int_at_least,
    layer_sizes,
    ppo_flag,
    seed_flag,
)
from .user_code import add_import_arg


def build(cmds) -> argparse.ArgumentParser:
    """The parser; ``cmds`` holds the ``cmd_<name>(args)`` functions (the
    package, looked up now, so a test can replace one)."""
    parser = Parser(prog="jaxflock", description="Leader-based 3-D drone flocking in JAX.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sim = sub.add_parser(
        "simulate",
        help="run whole episodes and report the paper's numbers",
        description="Run whole episodes; print drones alive at the end, mean per-drone update "
        "time and mean leader distance; write summary.json, series.json and plots.",
    )
    add_scene_args(sim)
    add_policy_args(sim)
    sim.add_argument("--out", default="runs/simulate", help="output directory (default runs/simulate)")
    sim.add_argument("--chunk", type=int_at_least(1, "--chunk"), default=250, help="steps per timed jitted scan")
    sim.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    sim.add_argument("--quiet", action="store_true", help="no progress line")
    add_kernel_args(sim)
    add_rules_args(sim)
    add_import_arg(sim)
    sim.set_defaults(func=cmds.cmd_simulate)

    rep = sub.add_parser(
        "replay",
        help="replay a policy in the PyBullet reference environment and compare",
        description="Run the same scene, path and policy in JAX and in the PyBullet reference "
        "environment from the same start; print both engines' numbers side by side; "
        "write parity_report.json and position_error.png. Exit code 1 when the engines "
        "disagree beyond --tolerance.",
    )
    rep.add_argument("--engine", choices=("pybullet",), default="pybullet", help="the reference engine (pybullet)")
    add_scene_args(rep)
    add_policy_args(rep)
    rep.add_argument(
        "--precision",
        choices=("float64", "float32"),
        default=None,
        help="JAX precision (default float64: compares the dynamics, not float32 rounding; "
        "float32 with --scenes, the speed path)",
    )
    rep.add_argument(
        "--tolerance",
        type=checks.flag("--tolerance", checks.number, above=0.0, maximum=1e4),
        default=None,
        help="largest position difference that still agrees (default 1e-3; 1e-6 with --resync)",
    )
    mode = rep.add_mutually_exclusive_group()
    mode.add_argument(
        "--resync",
        type=int_at_least(0, "--resync"),
        default=None,
        metavar="W",
        help="whole-episode parity: every W steps restart PyBullet from the JAX snapshot and "
        "compare each window (SPEC 6.2; default 100). 0: one free run from the same start, "
        "which the flock's chaos parts after some 500-800 float64 steps",
    )
    mode.add_argument(
        "--scenes",
        type=int_at_least(2, "--scenes"),
        default=None,
        metavar="K",
        help="statistical parity: JAX against PyBullet on the random-K scenes of the test suite, "
        "paired differences of survivors and leader distance with 95 %% intervals (K >= 2: an "
        "interval needs two scenes)",
    )
    rep.add_argument("--out", default="runs/replay", help="output directory (default runs/replay)")
    rep.add_argument(
        "--gui", action="store_true", help="show the PyBullet window with a chase camera (needs a display)"
    )
    rep.add_argument("--video", default=None, help="render frames headless to this .gif (or .mp4 with ffmpeg)")
    rep.add_argument("--video-every", type=int_at_least(1, "--video-every"), default=20, help="steps between frames")
    rep.add_argument("--video-size", default="320x240", help="frame size WxH (default 320x240)")
    rep.add_argument("--quiet", action="store_true", help="no progress line")
    add_kernel_args(rep)
    add_rules_args(rep)
    add_import_arg(rep)
    rep.set_defaults(func=cmds.cmd_replay)

    ev = sub.add_parser(
        "evaluate",
        help="run policies on an evaluation suite with 95 %% intervals (SPEC 6.1)",
        description="Run every policy on the suite's scenes (the reference layout and random-K "
        "scenes, keys PRNGKey(10000 + k) for the test suite) as one vmapped rollout "
        "each; print one table with every policy side by side (reference value, "
        "random-K mean and 95 %% Student t interval); with --baseline, the paired "
        "differences on the same scenes. Writes evaluation.json and plots to --out.",
    )
    ev.add_argument(
        "policies",
        nargs="+",
        metavar="POLICY",
        help="boids:1 .. boids:4, weights:a,b,c,d,e, formation[:gains], a shipped model or a training run directory",
    )
    ev.add_argument("--baseline", default=None, help="compare every other policy with this one, paired")
    ev.add_argument(
        "--suite",
        choices=("test", "validation"),
        default="test",
        help="test: path test, reference + random-K (default); validation: random-K on the training "
        "paths, keys PRNGKey(20000 + k), for model selection",
    )
    ev.add_argument("--path", default=None, help="fly this path instead (shipped name or .json file)")
    ev.add_argument(
        "--obstacles", type=int_at_least(0, "--obstacles"), default=None, help="obstacles per field (default 750)"
    )
    ev.add_argument("--scenes", type=int_at_least(1, "--scenes"), default=32, help="random scenes K (default 32)")
    ev.add_argument("--drones", type=int_at_least(2, "--drones"), default=30, help="swarm size N (default 30)")
    ev.add_argument("--steps", type=int_at_least(1, "--steps"), default=None, help="stop after this many steps")
    ev.add_argument("--seed", type=seed_flag(), default=0, help="key of stochastic policies")
    ev.add_argument("--out", default="runs/evaluate", help="output directory (default runs/evaluate)")
    ev.add_argument(
        "--allow-unsafe-path",
        action="store_true",
        help="fly a path that starts under the floor or inside an obstacle, or leaves the world",
    )
    ev.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    ev.add_argument("--quiet", action="store_true", help="no progress lines")
    add_kernel_args(ev)
    add_rules_args(ev)
    add_import_arg(ev)
    ev.set_defaults(func=cmds.cmd_evaluate)

    rec = sub.add_parser(
        "record",
        help="fly the leader with the arrow keys and save the path",
        description="Open the PyBullet window (needs a display); the arrow keys steer the leader "
        "(left/right: yaw, up/down: pitch), q or Esc stops. The flight is saved in the "
        "leader-path format, usable as simulate --path FILE.",
    )
    rec.add_argument("--out", required=True, help="path file to write (.json)")
    rec.add_argument("--obstacles", type=int_at_least(0, "--obstacles"), default=750)
    rec.add_argument("--drones", type=int_at_least(2, "--drones"), default=30)
    rec.add_argument("--max-steps", type=int_at_least(1, "--max-steps"), default=20000)
    rec.add_argument("--fps", type=int_at_least(1, "--fps"), default=60, help="steps per second in the window")
    add_import_arg(rec)
    rec.set_defaults(func=cmds.cmd_record)

    tr = sub.add_parser(
        "train",
        help="train a learning approach with PPO",
        description="Train one of the paper's learning approaches with PPO on a training set "
        "(SPEC 6); writes metrics.csv, learning_curve.png and orbax checkpoints to --out.",
    )
    tr.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="an experiment file (experiments/<name>.toml): its [train] table sets every PPO field; "
        "flags given as well override it",
    )
    tr.add_argument(
        "--approach",
        default=None,
        metavar="APPROACH",
        help="weights: decentralised weights; central: centralised weights (brax ppo.train); "
        "vector1 / vector2: movement vector I / II; yawpitch: yaw/pitch rates; hybrid: the "
        "formation rule plus a learned correction (docs/formation.md); or one your --import file "
        "registers (required without --config)",
    )
    tr.add_argument(
        "--set", dest="training_set", default=None, help="training set: small, big or combi (default small)"
    )
    tr.add_argument(
        "--steps",
        dest="num_timesteps",
        type=drone_steps,
        default=None,
        help="member drone-steps to train (e.g. 5e6; default 2e6)",
    )
    tr.add_argument("--out", default=None, help="run directory (default runs/<config name> with --config)")
    tr.add_argument(
        "--envs",
        dest="num_envs",
        type=int_at_least(1, "--envs"),
        default=None,
        help="parallel environments (num_envs, default 32)",
    )
    tr.add_argument("--seed", type=ppo_flag("--seed", "seed"), default=None, help="seed (0..9999; default 0)")
    tr.add_argument(
        "--seeds",
        type=int_at_least(1, "--seeds"),
        default=1,
        help="train seeds --seed .. --seed + S - 1 side by side in one program, into --out/seed_<s>/",
    )
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    tr.add_argument(
        "--overwrite",
        action="store_true",
        help="empty the run directory --out first (a new run into a non-empty one is refused)",
    )
    tr.add_argument(
        "--random-fields", action="store_true", default=None, help="random obstacle fields cleared around the paths"
    )
    tr.add_argument("--no-random-starts", action="store_true", help="always start at the path start")
    tr.add_argument("--hidden", type=layer_sizes, default=None, help="hidden layer sizes of both networks (64,64)")
    for field in HYPERPARAMETER_FLAGS:
        flag = "--" + field.replace("_", "-")
        tr.add_argument(flag, dest=field, type=ppo_flag(flag, field), default=None, help=f"PPO {field} (brax name)")
    tr.add_argument("--step-kernel", action="store_true", default=None, help=STEP_KERNEL_HELP)
    add_rules_args(tr, default=None)
    tr.add_argument(
        "--minibatch-unit",
        choices=("swarm", "drone"),
        default=None,
        help="SGD minibatches of whole swarm-trajectories (default, the recipes') or of single drones' "
        "trajectories from all swarms",
    )
    tr.add_argument(
        "--parametrisation",
        choices=("gaussian", "tanh"),
        default=None,
        help="the policy's distribution: gaussian (default: a Gaussian with a learned log std per action, "
        "Stable-Baselines3's) or tanh (brax's tanh-squashed Gaussian, every run before 2026-12-22)",
    )
    tr.add_argument(
        "--initial-std",
        dest="initial_std",
        type=checks.flag("--initial-std", checks.number, above=0.0, maximum=1e3),
        default=None,
        metavar="S",
        help="the Gaussian policy's standard deviation at the start, in action units (default 1.0, "
        "Stable-Baselines3's); recorded in the run's network",
    )
    tr.add_argument(
        "--observation-statistics",
        dest="observation_statistics",
        choices=("step", "iteration"),
        default=None,
        help="when the observation normaliser learns: every step before acting (default) or once per "
        "iteration (every run before 2026-12-22)",
    )
    tr.add_argument(
        "--sgd-kernel",
        action="store_true",
        default=None,
        help="the networks' forward and backward in SGD by jaxflock's CPU kernel (faster; the same "
        "function to float rounding, so another draw of the recipe; recorded in the config)",
    )
    tr.add_argument(
        "--checkpoint-every",
        type=int_at_least(1, "--checkpoint-every"),
        default=10,
        help="iterations between checkpoints, run as one lax.scan per host call (default 10)",
    )
    tr.add_argument("--quiet", action="store_true")
    tr.add_argument(
        "--tensorboard",
        default=None,
        metavar="DIR",
        help="also write every iteration's metrics as TensorBoard event files to DIR (tensorboardX)",
    )
    dist = tr.add_argument_group(
        "several processes (jax.distributed)",
        "train one run across processes and hosts: every process runs this same command with its own "
        "--process-id (or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID set); environments are "
        "sharded over the devices of all of them and process 0 writes --out",
    )
    dist.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help="address of process 0's coordination service (a free port on process 0's host)",
    )
    dist.add_argument("--num-processes", type=int_at_least(1, "--num-processes"), default=None)
    dist.add_argument("--process-id", type=int_at_least(0, "--process-id"), default=None)
    dist.add_argument(
        "--distributed",
        action="store_true",
        help="join the cluster jax.distributed detects itself (SLURM, Open MPI) without the flags above",
    )
    add_import_arg(tr)
    tr.set_defaults(func=cmds.cmd_train)

    mod = sub.add_parser(
        "models",
        help="list the trained models shipped in this install",
        description="The shipped models (load them by name: --policy NAME, jaxflock evaluate NAME, "
        "jaxflock.load_policy(NAME)), with how each was selected.",
    )
    add_import_arg(mod)
    mod.set_defaults(func=cmds.cmd_models)

    lay = sub.add_parser("layouts", help="print the observation layouts of the learning approaches (markdown)")
    lay.add_argument("--write", default=None, help="write them into this markdown file instead")
    add_import_arg(lay)
    lay.set_defaults(func=cmds.cmd_layouts)

    mk = sub.add_parser("make-paths", help="regenerate the shipped leader paths with the autopilot")
    mk.add_argument("--out", default=None, help="directory (default: the package's data/paths)")
    add_import_arg(mk)
    mk.set_defaults(func=cmds.cmd_make_paths)
    return parser
