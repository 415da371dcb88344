"""Command line: ``jaxflock simulate`` (and ``python -m jaxflock simulate``).

Every bad input ends in one line ``jaxflock: error: ...`` naming the value,
and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line (no usage dump)."""

    def error(self, message):
        self.exit(2, f"jaxflock: error: {message} (see {self.prog} --help)\n")


# ----------------------------------------------------------- argument types
def _int_at_least(minimum: int, what: str):
    def parse(text: str) -> int:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be an integer, got {text!r}") from None
        if not value.is_integer():
            raise argparse.ArgumentTypeError(f"{what} must be an integer, got {text!r}")
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{what} must be >= {minimum}, got {text!r}")
        return int(value)

    return parse


def _positive(what: str):
    def parse(text: str) -> float:
        from .scene import check_positive

        try:
            return check_positive(what, text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(f"{err}") from None

    return parse


def _weights(text: str) -> tuple[float, ...]:
    from .policies import check_weights

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"weights must be 5 comma-separated numbers, got {text!r}") from None
    try:
        return tuple(check_weights(values))
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _steps(text: str) -> int:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--steps must be a number of drone-steps like 2e6, got {text!r}") from None
    if not (value >= 1 and value.is_integer()):
        raise argparse.ArgumentTypeError(f"--steps must be a positive whole number, got {text!r}")
    return int(value)


def _layers(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--hidden must be comma-separated sizes like 64,64, got {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"--hidden sizes must be positive, got {text!r}")
    return sizes


def _option(text: str) -> int:
    if text not in {"1", "2", "3", "4"}:
        raise argparse.ArgumentTypeError(f"unknown boids option {text!r}: use 1, 2, 3 or 4")
    return int(text)


def _add_scene_args(p: argparse.ArgumentParser):
    g = p.add_argument_group("scene")
    g.add_argument("--obstacles", type=_int_at_least(0, "--obstacles"), default=750,
                   help="sphere obstacles in the field (default 750)")
    g.add_argument("--drones", type=_int_at_least(2, "--drones"), default=30, help="swarm size N, leader included (default 30)")
    g.add_argument("--path", default="test", help="leader path: train_1, train_2, train_3, test, or a .json file (default test)")
    g.add_argument("--envs", type=_int_at_least(1, "--envs"), default=1,
                   help="environments run at once; more than 1 uses random starts and fields (default 1)")
    g.add_argument("--layout", choices=("reference", "random"), default=None,
                   help="reference: the paper's layout; random: from --seed (default: reference for 1 env, random for more)")
    g.add_argument("--seed", type=_int_at_least(0, "--seed"), default=0, help="seed of random layouts and policies")
    g.add_argument("--steps", type=_int_at_least(1, "--steps"), default=None, help="stop after this many steps")
    g.add_argument("--speed", type=_positive("--speed"), default=None, help="units per step (default 0.1)")
    g.add_argument("--radius", type=_positive("--radius"), default=None, help="perception radius R (default 5.0)")
    g.add_argument("--allow-unsafe-path", action="store_true",
                   help="fly a path that starts under the floor or inside an obstacle, or leaves the world "
                        "(refused by default)")


def _add_policy_args(p: argparse.ArgumentParser):
    g = p.add_argument_group("policy")
    g.add_argument("--approach", default=None,
                   help="boids (default), or with --policy the trained approach (checked against the checkpoint)")
    g.add_argument("--option", type=_option, default=None, help="boids weight option 1-4 (SPEC 4; default 4)")
    g.add_argument("--weights", type=_weights, default=None,
                   help="custom boids weights ali,coh,sep,lead,avo (e.g. 0.4,0.8,0.2,0.5,0.6)")
    g.add_argument("--policy", default=None, help="a trained policy: a run directory or checkpoint")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="jaxflock", description="Leader-based 3-D drone flocking in JAX.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sim = sub.add_parser("simulate", help="run whole episodes and report the paper's numbers",
                         description="Run whole episodes; print drones alive at the end, mean per-drone update "
                                     "time and mean leader distance; write summary.json, series.json and plots.")
    _add_scene_args(sim)
    _add_policy_args(sim)
    sim.add_argument("--out", default="runs/simulate", help="output directory (default runs/simulate)")
    sim.add_argument("--chunk", type=_int_at_least(1, "--chunk"), default=250, help="steps per timed jitted scan")
    sim.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    sim.add_argument("--quiet", action="store_true", help="no progress line")
    sim.set_defaults(func=cmd_simulate)

    rep = sub.add_parser("replay", help="replay a policy in the PyBullet reference environment and compare",
                         description="Run the same scene, path and policy in JAX and in the PyBullet reference "
                                     "environment from the same start; print both engines' numbers side by side; "
                                     "write parity_report.json and position_error.png. Exit code 1 when the engines "
                                     "disagree beyond --tolerance.")
    rep.add_argument("--engine", choices=("pybullet",), default="pybullet", help="the reference engine (pybullet)")
    _add_scene_args(rep)
    _add_policy_args(rep)
    rep.add_argument("--precision", choices=("float64", "float32"), default=None,
                     help="JAX precision (default float64: compares the dynamics, not float32 rounding; "
                          "float32 with --scenes, the speed path)")
    rep.add_argument("--tolerance", type=_positive("--tolerance"), default=None,
                     help="largest position difference that still agrees (default 1e-3; 1e-6 with --resync)")
    mode = rep.add_mutually_exclusive_group()
    mode.add_argument("--resync", type=_int_at_least(0, "--resync"), default=None, metavar="W",
                      help="whole-episode parity: every W steps restart PyBullet from the JAX snapshot and "
                           "compare each window (SPEC 6.2; default 100). 0: one free run from the same start, "
                           "which the flock's chaos parts after some 500-800 float64 steps")
    mode.add_argument("--scenes", type=_int_at_least(1, "--scenes"), default=None, metavar="K",
                      help="statistical parity: JAX against PyBullet on the random-K scenes of the test suite, "
                           "paired differences of survivors and leader distance with 95 %% intervals")
    rep.add_argument("--out", default="runs/replay", help="output directory (default runs/replay)")
    rep.add_argument("--gui", action="store_true", help="show the PyBullet window with a chase camera (needs a display)")
    rep.add_argument("--video", default=None, help="render frames headless to this .gif (or .mp4 with ffmpeg)")
    rep.add_argument("--video-every", type=_int_at_least(1, "--video-every"), default=20, help="steps between frames")
    rep.add_argument("--video-size", default="320x240", help="frame size WxH (default 320x240)")
    rep.add_argument("--quiet", action="store_true", help="no progress line")
    rep.set_defaults(func=cmd_replay)

    ev = sub.add_parser("evaluate", help="run policies on an evaluation suite with 95 %% intervals (SPEC 6.1)",
                        description="Run every policy on the suite's scenes (the reference layout and random-K "
                                    "scenes, keys PRNGKey(10000 + k) for the test suite) as one vmapped rollout "
                                    "each; print one table with every policy side by side (reference value, "
                                    "random-K mean and 95 %% Student t interval); with --baseline, the paired "
                                    "differences on the same scenes. Writes evaluation.json and plots to --out.")
    ev.add_argument("policies", nargs="+", metavar="POLICY",
                    help="boids:1 .. boids:4, weights:a,b,c,d,e, or a training run directory")
    ev.add_argument("--baseline", default=None, help="compare every other policy with this one, paired")
    ev.add_argument("--suite", choices=("test", "validation"), default="test",
                    help="test: path test, reference + random-K (default); validation: random-K on the training "
                         "paths, keys PRNGKey(20000 + k), for model selection")
    ev.add_argument("--path", default=None, help="fly this path instead (shipped name or .json file)")
    ev.add_argument("--obstacles", type=_int_at_least(0, "--obstacles"), default=None,
                    help="obstacles per field (default 750)")
    ev.add_argument("--scenes", type=_int_at_least(1, "--scenes"), default=32, help="random scenes K (default 32)")
    ev.add_argument("--drones", type=_int_at_least(2, "--drones"), default=30, help="swarm size N (default 30)")
    ev.add_argument("--steps", type=_int_at_least(1, "--steps"), default=None, help="stop after this many steps")
    ev.add_argument("--seed", type=_int_at_least(0, "--seed"), default=0, help="key of stochastic policies")
    ev.add_argument("--out", default="runs/evaluate", help="output directory (default runs/evaluate)")
    ev.add_argument("--allow-unsafe-path", action="store_true",
                    help="fly a path that starts under the floor or inside an obstacle, or leaves the world")
    ev.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    ev.add_argument("--quiet", action="store_true", help="no progress lines")
    ev.set_defaults(func=cmd_evaluate)

    rec = sub.add_parser("record", help="fly the leader with the arrow keys and save the path",
                         description="Open the PyBullet window (needs a display); the arrow keys steer the leader "
                                     "(left/right: yaw, up/down: pitch), q or Esc stops. The flight is saved in the "
                                     "leader-path format, usable as simulate --path FILE.")
    rec.add_argument("--out", required=True, help="path file to write (.json)")
    rec.add_argument("--obstacles", type=_int_at_least(0, "--obstacles"), default=750)
    rec.add_argument("--drones", type=_int_at_least(2, "--drones"), default=30)
    rec.add_argument("--max-steps", type=_int_at_least(1, "--max-steps"), default=20000)
    rec.add_argument("--fps", type=_int_at_least(1, "--fps"), default=60, help="steps per second in the window")
    rec.set_defaults(func=cmd_record)

    tr = sub.add_parser("train", help="train a learning approach with PPO",
                        description="Train one of the paper's learning approaches with PPO on a training set "
                                    "(SPEC 6); writes metrics.csv, learning_curve.png and orbax checkpoints to --out.")
    tr.add_argument("--config", default=None, metavar="FILE",
                    help="an experiment file (experiments/<name>.toml): its [train] table sets every PPO field; "
                         "flags given as well override it")
    tr.add_argument("--approach", default=None, choices=("weights", "central", "vector1", "vector2", "yawpitch"),
                    help="weights: decentralised weights; central: centralised weights (brax ppo.train); "
                         "vector1 / vector2: movement vector I / II; yawpitch: yaw/pitch rates (required "
                         "without --config)")
    tr.add_argument("--set", dest="training_set", default=None,
                    help="training set: small, big or combi (default small)")
    tr.add_argument("--steps", dest="num_timesteps", type=_steps, default=None,
                    help="member drone-steps to train (e.g. 5e6; default 2e6)")
    tr.add_argument("--out", default=None, help="run directory (default runs/<config name> with --config)")
    tr.add_argument("--envs", dest="num_envs", type=_int_at_least(1, "--envs"), default=None,
                    help="parallel environments (num_envs, default 32)")
    tr.add_argument("--seed", type=_int_at_least(0, "--seed"), default=None, help="seed (0..9999; default 0)")
    tr.add_argument("--seeds", type=_int_at_least(1, "--seeds"), default=1,
                    help="train seeds --seed .. --seed + S - 1 side by side in one program, into --out/seed_<s>/")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its latest checkpoint")
    tr.add_argument("--overwrite", action="store_true",
                    help="empty the run directory --out first (a new run into a non-empty one is refused)")
    tr.add_argument("--random-fields", action="store_true", default=None,
                    help="random obstacle fields cleared around the paths")
    tr.add_argument("--no-random-starts", action="store_true", help="always start at the path start")
    tr.add_argument("--hidden", type=_layers, default=None, help="hidden layer sizes of both networks (64,64)")
    for flag, field, kind in (("--learning-rate", "learning_rate", float), ("--entropy-cost", "entropy_cost", float),
                              ("--discounting", "discounting", float), ("--reward-scaling", "reward_scaling", float),
                              ("--unroll-length", "unroll_length", int), ("--batch-size", "batch_size", int),
                              ("--num-minibatches", "num_minibatches", int),
                              ("--num-updates-per-batch", "num_updates_per_batch", int),
                              ("--episode-length", "episode_length", int)):
        tr.add_argument(flag, dest=field, type=kind, default=None, help=f"PPO {field} (brax name)")
    tr.add_argument("--sgd-kernel", action="store_true", default=None,
                    help="the networks' forward and backward in SGD by jaxflock's CPU kernel (faster; the same "
                         "function to float rounding, so another draw of the recipe; recorded in the config)")
    tr.add_argument("--checkpoint-every", type=_int_at_least(1, "--checkpoint-every"), default=10,
                    help="iterations between checkpoints, run as one lax.scan per host call (default 10)")
    tr.add_argument("--quiet", action="store_true")
    dist = tr.add_argument_group(
        "several processes (jax.distributed)",
        "train one run across processes and hosts: every process runs this same command with its own "
        "--process-id (or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID set); environments are "
        "sharded over the devices of all of them and process 0 writes --out")
    dist.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                      help="address of process 0's coordination service (a free port on process 0's host)")
    dist.add_argument("--num-processes", type=_int_at_least(1, "--num-processes"), default=None)
    dist.add_argument("--process-id", type=_int_at_least(0, "--process-id"), default=None)
    dist.add_argument("--distributed", action="store_true",
                      help="join the cluster jax.distributed detects itself (SLURM, Open MPI) without the flags above")
    tr.set_defaults(func=cmd_train)

    mod = sub.add_parser("models", help="list the trained models shipped in this install",
                         description="The shipped models (load them by name: --policy NAME, jaxflock evaluate NAME, "
                                     "jaxflock.load_policy(NAME)), with how each was selected.")
    mod.set_defaults(func=cmd_models)

    lay = sub.add_parser("layouts", help="print the observation layouts of the learning approaches (markdown)")
    lay.add_argument("--write", default=None, help="write them into this markdown file instead")
    lay.set_defaults(func=cmd_layouts)

    mk = sub.add_parser("make-paths", help="regenerate the shipped leader paths with the autopilot")
    mk.add_argument("--out", default=None, help="directory (default: the package's data/paths)")
    mk.set_defaults(func=cmd_make_paths)
    return parser


# ------------------------------------------------------------------- helpers
def resolve_policy(args):
    """The policy object and a label from --approach/--option/--weights/--policy."""
    from . import approaches
    from .policies import BoidsPolicy

    if args.approach is not None:
        approaches.get(args.approach)  # names an unknown approach
    if args.policy is not None:
        if args.option is not None or args.weights is not None:
            raise CliError("--policy runs a trained network: drop --option/--weights")
        from .learning.shipped import load

        policy = load(args.policy, approach=args.approach)
        args.approach = policy.approach
        return policy, f"{policy.approach} policy {os.path.basename(os.path.normpath(args.policy))}"
    args.approach = args.approach or "boids"
    if args.approach != "boids":
        raise CliError(f"approach {args.approach!r} needs a trained policy: pass --policy RUN_DIR")
    if args.weights is not None and args.option is not None:
        raise CliError("give --option or --weights, not both")
    if args.weights is not None:
        return BoidsPolicy.custom(args.weights), "boids custom " + ",".join(f"{w:g}" for w in args.weights)
    option = 4 if args.option is None else args.option
    return BoidsPolicy.option(option), f"boids option {option}"


def build_scenes(args, path):
    """E scenes: the reference layout, or random layouts cleared around the path."""
    import jax

    from .scene import Scene

    from .env import check_fits
    from .paths import check_path_safety

    world = world_config(args)
    layout = args.layout or ("reference" if args.envs == 1 else "random")
    # before anything is allocated: a run that cannot fit is refused, naming the estimate
    check_fits(args.envs, args.drones, args.obstacles, scenes=1 if layout == "reference" else args.envs)
    if layout == "reference":
        scenes = [Scene.reference(args.obstacles, n_drones=args.drones, world=world)] * args.envs
    else:
        keys = jax.random.split(jax.random.PRNGKey(args.seed), args.envs)
        traj = path.trajectory(world)
        scenes = [Scene.random(k, args.obstacles, n_drones=args.drones, world=world, clear_path=traj) for k in keys]
    if not getattr(args, "allow_unsafe_path", False):
        for scene in {id(s): s for s in scenes}.values():
            check_path_safety(path, scene)
    return scenes, layout


def world_config(args):
    from .scene import WorldConfig

    changes = {k: v for k, v in (("speed", args.speed), ("perception_radius", args.radius)) if v is not None}
    return WorldConfig(**changes)


def _removal_kinds() -> tuple[str, ...]:
    from .dynamics import KIND_NAMES  # imported when printing, after JAX is up (see main)

    return KIND_NAMES[1:]


def _fmt(value, std=None, digits=2) -> str:
    if value is None:
        return "-"
    text = f"{value:.{digits}f}"
    if std is not None:
        text += f" +- {std:.{digits}f}"
    return text


def print_table(summary: dict, paper: tuple | None, stream=None):
    stream = stream or sys.stdout
    n = summary["n_drones"]
    whole = 0 if summary["envs"] == 1 else 1
    rows = [
        ("drones alive at end", f"{_fmt(summary['alive_end'], summary.get('alive_end_std'), whole)} / {n}",
         f"{paper[0]} / 30" if paper else ""),
        ("update time per drone (ms)", _fmt(summary["update_ms"], summary.get("update_ms_std"), 5),
         f"{paper[1]:.2f}" if paper else ""),
        ("mean leader distance", _fmt(summary["mean_leader_distance"], summary.get("mean_leader_distance_std")),
         f"{paper[2]:.2f}" if paper else ""),
        ("steps", _fmt(summary["steps"], summary.get("steps_std"), 0), ""),
        ("collisions floor/obstacle/drone",
         "/".join(_fmt(summary["collisions"][k], None, whole)
                  for k in _removal_kinds()), ""),
    ]
    head = (f"{summary['policy']} | path {summary['path']} | {summary['obstacles']} obstacles | "
            f"{n} drones | {summary['envs']} env(s), {summary['layout']} layout")
    w0 = max(len(r[0]) for r in rows)
    w1 = max(max(len(r[1]) for r in rows), len("jaxflock"))
    print(head, file=stream)
    print(f"{'':<{w0}}  {'jaxflock':>{w1}}  {'paper (Table 2)' if paper else ''}", file=stream)
    for a, b, c in rows:
        print(f"{a:<{w0}}  {b:>{w1}}  {c}", file=stream)


# ------------------------------------------------------------------ commands
SIMULATE_FILES = ("summary.json", "series.json", "alive.png", "update_time.png", "leader_distance.png")
REPLAY_FILES = ("parity_report.json", "position_error.png")
def cmd_simulate(args) -> int:
    import warnings

    import jax

    from . import env as env_mod
    from .evaluation import PAPER_TABLE2, series_dict, summarise
    from .outputs import check_output_dir, staged_output
    from .paths import LeaderPath
    from .runtime import machine_info, progress_printer
    from .viz import plot_series

    check_output_dir(args.out, SIMULATE_FILES)
    path = LeaderPath.load(args.path)
    policy, label = resolve_policy(args)
    scenes, layout = build_scenes(args, path)
    env = env_mod.FlockEnv(scenes if args.envs > 1 else scenes[0], path)
    progress = None if args.quiet else progress_printer()
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # empty means on steps without members are expected
        run = env.rollout(policy, steps=args.steps, key=jax.random.PRNGKey(args.seed), chunk=args.chunk,
                          progress=progress)
        per_env = run.per_env()
        series = series_dict(run, run.chunk)
    base = {
        "approach": args.approach,
        "policy": label,
        "weights": [round(float(w), 6) for w in np.asarray(policy.weights)] if args.approach == "boids" else None,
        "policy_dir": args.policy,
        "n_drones": env.n_drones,
        "obstacles": args.obstacles,
        "obstacles_kept": [s.n_obstacles for s in scenes],
        "path": path.name,
        "path_steps": len(path),
        "envs": args.envs,
        "layout": layout,
        "seed": args.seed,
        "wall_seconds": time.perf_counter() - t0,
        "machine": machine_info(),
    }
    summary = summarise(per_env, base)
    with staged_output(args.out) as tmp:
        with open(os.path.join(tmp, "summary.json"), "w") as fh:
            json.dump(summary, fh, indent=1)
        with open(os.path.join(tmp, "series.json"), "w") as fh:
            json.dump(series, fh)
        if not args.no_plots:
            plot_series(series, tmp, env.n_drones, label)
    option = args.option if args.option is not None else (4 if args.weights is None else None)
    paper = PAPER_TABLE2.get(option) if args.approach == "boids" and args.drones == 30 else None
    print_table(summary, paper)
    if args.envs == 1:
        print("one scene is one draw of a chaotic flock: `jaxflock evaluate` gives means with 95 % intervals")
    print(f"wrote {args.out}/summary.json, series.json" + ("" if args.no_plots else " and 3 plots"))
    return 0


def _video_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise CliError(f"--video-size must look like 320x240, got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise CliError(f"--video-size must be between 16 and 4096 pixels a side, got {text!r}")
    return w, h


def print_side_by_side(rows: list[tuple[str, str, str]], head: str, stream=None):
    stream = stream or sys.stdout
    w0 = max(len(r[0]) for r in rows)
    w1 = max(max(len(r[1]) for r in rows), len("jax"))
    print(head, file=stream)
    print(f"{'':<{w0}}  {'jax':>{w1}}  pybullet", file=stream)
    for a, b, c in rows:
        print(f"{a:<{w0}}  {b:>{w1}}  {c}", file=stream)


def check_suite(suite, args) -> None:
    """Refuse a suite that will not fit in memory, or whose path is unsafe
    (start under the floor or in a reference obstacle, or under the floor later)."""
    from .env import check_fits
    from .paths import LeaderPath, check_path_safety
    from .scene import Scene

    envs = suite.scenes + int(suite.reference)
    check_fits(envs, suite.n_drones, suite.obstacles, scenes=envs)
    if getattr(args, "allow_unsafe_path", False):
        return
    scene = Scene.reference(suite.obstacles if suite.reference else 0, n_drones=suite.n_drones)
    for p in suite.paths:
        check_path_safety(LeaderPath.load(p), scene)


def cmd_evaluate(args) -> int:
    from . import evaluation
    from .runtime import progress_printer
    from .outputs import check_output_dir, staged_output
    from .runtime import machine_info

    check_output_dir(args.out, ("evaluation.json", "survivors.png", "leader_distance.png",
                                "survivors_per_scene.png"))
    names = list(dict.fromkeys(args.policies))  # a policy named twice runs once
    if args.baseline is not None and args.baseline not in names:
        names.insert(0, args.baseline)
    policies = [(name, evaluation.parse_policy(name)) for name in names]
    suite = evaluation.Suite.named(args.suite, path=args.path, obstacles=args.obstacles, scenes=args.scenes,
                                   n_drones=args.drones)
    check_suite(suite, args)
    printers: dict = {}

    def progress(name, done, total, seconds):
        printers.setdefault(name, progress_printer(f"{name}: "))(done, total, seconds)

    t0 = time.perf_counter()
    ev = evaluation.evaluate(policies, suite, baseline=args.baseline, steps=args.steps, seed=args.seed,
                             progress=None if args.quiet else progress)
    result = ev.to_json()
    result.update({"wall_seconds": time.perf_counter() - t0, "steps_limit": args.steps, "machine": machine_info()})
    with staged_output(args.out) as tmp:
        with open(os.path.join(tmp, "evaluation.json"), "w") as fh:
            json.dump(result, fh, indent=1)
        if not args.no_plots:
            evaluation.plot_evaluation(ev, tmp)
    print(ev.table())
    print(f"wrote {args.out}/evaluation.json" + ("" if args.no_plots else
                                                 ", survivors.png, leader_distance.png, survivors_per_scene.png"))
    return 0


def cmd_replay(args) -> int:
    import jax

    if args.precision is None:
        args.precision = "float32" if args.scenes is not None else "float64"
    if args.resync is None and args.scenes is None:
        args.resync = 100  # SPEC 6.2: whole episodes are compared in windows
    if args.resync == 0:
        args.resync = None  # a free run
    if args.tolerance is None:
        args.tolerance = 1e-6 if args.resync is not None else 1e-3
    # every array of this run takes this precision; the caller's setting is restored after
    with jax.enable_x64(args.precision == "float64"):
        if args.scenes is not None:
            return _replay_statistical(args)
        return _replay(args)


def _replay_statistical(args) -> int:
    import jax

    from .runtime import progress_printer
    from .evaluation import Suite
    from .outputs import check_output_dir, staged_output
    from .parity.compare import replay_statistical
    from .runtime import machine_info
    from .viz import plot_per_scene

    if args.gui or args.video:
        raise CliError("--scenes runs many scenes headless: drop --gui/--video")
    if args.layout is not None or args.envs != 1:
        raise CliError("--scenes uses the suite's random scenes: drop --layout/--envs")
    check_output_dir(args.out, ("parity_report.json", "parity_scenes.png"))
    policy, label = resolve_policy(args)
    suite = Suite.named("test", path=args.path if args.path != "test" else None, obstacles=args.obstacles,
                        scenes=args.scenes, n_drones=args.drones)
    check_suite(suite, args)
    progress = None if args.quiet else progress_printer("pybullet scene ")
    report = replay_statistical(suite, policy, steps=args.steps, key=jax.random.PRNGKey(args.seed),
                                progress=progress)
    result = report.to_json()
    result.update({"policy": label, "approach": args.approach, "machine": machine_info()})
    with staged_output(args.out) as tmp:
        with open(os.path.join(tmp, "parity_report.json"), "w") as fh:
            json.dump(result, fh, indent=1)
        plot_per_scene({f"JAX {args.precision}": [r["alive_end_jax"] for r in report.per_scene],
                        "PyBullet": [r["alive_end_pybullet"] for r in report.per_scene]}, {},
                       os.path.join(tmp, "parity_scenes.png"),
                       f"{label}: drones alive at the end, random-{args.scenes}", "drones alive at end")
    print(f"{label} | random-{args.scenes} scenes of suite test ({suite.describe()['key_stream']}) | "
          f"JAX {args.precision} vs PyBullet float64")
    for m, text in (("alive_end", "drones alive at end"), ("mean_leader_distance", "mean leader distance")):
        p = report.paired[m]
        jm = np.mean([r[f"{m}_jax"] for r in report.per_scene if r[f"{m}_jax"] is not None])
        bm = np.mean([r[f"{m}_pybullet"] for r in report.per_scene if r[f"{m}_pybullet"] is not None])
        print(f"{text:22s} jax {jm:7.2f}  pybullet {bm:7.2f}  paired jax - pybullet {p['mean']:+.2f} "
              f"[{p['ci_low']:+.2f}, {p['ci_high']:+.2f}] ({p['verdict']})" if p["ci_low"] is not None else
              f"{text:22s} jax {jm:7.2f}  pybullet {bm:7.2f}  (one scene: no interval)")
    print(f"engines {'agree' if report.agree else 'DISAGREE'} statistically "
          f"(every 95 % interval of the paired differences {'contains' if report.agree else 'must contain'} 0)")
    print(f"wrote {args.out}/parity_report.json and parity_scenes.png")
    return 0 if report.agree else 1


def _replay(args) -> int:
    import jax

    from .runtime import progress_printer
    from .parity.bullet_env import BulletFlockEnv
    from .outputs import check_output_dir, check_output_file, staged_output
    from .parity.compare import replay, replay_windows
    from .parity.viewer import VideoWriter, has_display
    from .paths import LeaderPath
    from .runtime import machine_info
    from .viz import plot_position_error

    if args.envs != 1:
        raise CliError(f"replay runs one environment, got --envs {args.envs}")
    if args.gui and not has_display():
        raise CliError("--gui needs a display (DISPLAY is not set); use --video FILE.gif to render headless")
    size = _video_size(args.video_size) if args.video else None
    check_output_dir(args.out, REPLAY_FILES)
    if args.video:
        check_output_file(args.video, "--video")
    path = LeaderPath.load(args.path)
    policy, label = resolve_policy(args)
    scenes, layout = build_scenes(args, path)
    scene = scenes[0]
    writer = VideoWriter(args.video) if args.video else None
    bullet = BulletFlockEnv(scene, path, gui=args.gui, visuals=bool(args.gui or args.video))

    def on_step(t: int):
        if args.gui:
            bullet.chase_camera()
        if writer is not None and t % args.video_every == 0:
            writer.add(bullet.render(*size))

    progress = None if args.quiet else progress_printer("pybullet ")
    try:
        if args.resync is not None:
            report = replay_windows(scene, path, policy, window=args.resync, steps=args.steps,
                                    key=jax.random.PRNGKey(args.seed), tolerance=args.tolerance, bullet=bullet,
                                    progress=progress, on_step=on_step)
        else:
            report = replay(scene, path, policy, steps=args.steps, key=jax.random.PRNGKey(args.seed),
                            tolerance=args.tolerance, bullet=bullet, progress=progress, on_step=on_step)
    finally:
        bullet.close()
    result = report.to_json()
    result.update({"policy": label, "approach": args.approach, "path": path.name, "obstacles": args.obstacles,
                   "n_drones": scene.n_drones, "layout": layout, "machine": machine_info()})
    with staged_output(args.out) as tmp:
        with open(os.path.join(tmp, "parity_report.json"), "w") as fh:
            json.dump(result, fh, indent=1)
        plot_position_error(report.position_error(), args.tolerance, os.path.join(tmp, "position_error.png"),
                            f"{label}, path {path.name}, {args.precision}")
    if writer is not None:
        print(f"wrote {writer.close()}")
    if args.resync is not None:
        return _print_windows(report, result, label, path, args, scene)
    j, b = result["jax"], result["pybullet"]
    rows = [
        ("drones alive at end", f"{j['alive_end']} / {scene.n_drones}", f"{b['alive_end']} / {scene.n_drones}"),
        ("update time per drone (ms)", _fmt(j["update_ms"], None, 5), _fmt(b["update_ms"], None, 5)),
        ("mean leader distance", _fmt(j["mean_leader_distance"]), _fmt(b["mean_leader_distance"])),
        ("steps", str(j["steps"]), str(b["steps"])),
        ("collisions floor/obstacle/drone", "/".join(str(j["collisions"][k]) for k in _removal_kinds()),
         "/".join(str(b["collisions"][k]) for k in _removal_kinds())),
    ]
    print_side_by_side(rows, f"{label} | path {path.name} | {args.obstacles} obstacles | {scene.n_drones} drones | "
                             f"JAX {args.precision} vs PyBullet")
    verdict = "agree" if report.agree else "DISAGREE"
    print(f"engines {verdict}: {len(report.jax.events())} removal events "
          f"{'identical' if report.events_agree else 'differ'}, max position error "
          f"{report.max_position_error:.3g} (tolerance {args.tolerance:g})")
    if not report.events_agree and report.first_disagreement():
        print(f"first difference: {report.first_disagreement()}")
    print(f"wrote {args.out}/parity_report.json and position_error.png")
    return 0 if report.agree else 1


def _print_windows(report, result, label, path, args, scene) -> int:
    j = result["jax"]
    print(f"{label} | path {path.name} | {args.obstacles} obstacles | {scene.n_drones} drones | JAX {args.precision} "
          f"vs PyBullet, re-synchronised every {args.resync} steps")
    print(f"steps {result['steps']}, JAX: alive at end {j['alive_end']} / {scene.n_drones}, mean leader distance "
          f"{_fmt(j['mean_leader_distance'])}, removals floor/obstacle/drone "
          + "/".join(str(j["collisions"][k]) for k in _removal_kinds()))
    verdict = "agree" if report.agree else "DISAGREE"
    print(f"engines {verdict}: {report.windows_agree} of {report.windows} windows agree ({result['events']} removal "
          f"events), max position error in a window {report.max_window_position_error:.3g} "
          f"(tolerance {args.tolerance:g})")
    if not report.agree:
        bad = next(r for r in result["per_window"] if not r["agree"])
        print(f"first disagreeing window {bad['window']} (steps {bad['start']}-{bad['start'] + bad['steps'] - 1}): "
              f"jax {bad['events_jax']} pybullet {bad['events_pybullet']}, error {bad['max_position_error']:.3g}")
    print(f"wrote {args.out}/parity_report.json and position_error.png")
    return 0 if report.agree else 1


def cmd_record(args) -> int:
    from .parity.bullet_env import BulletFlockEnv
    from .parity.viewer import gui_key_events, has_display, record_flight
    from .paths import LeaderPath
    from .policies import BoidsPolicy
    from .scene import Scene

    if not args.out.endswith(".json"):
        raise CliError(f"--out must be a .json file, got {args.out!r}")
    if not has_display():
        raise CliError("record needs a display for the PyBullet window (DISPLAY is not set)")
    scene = Scene.reference(args.obstacles, n_drones=args.drones)
    start = scene.starts[0]
    placeholder = LeaderPath(np.zeros(args.max_steps, np.int8), start)
    bullet = BulletFlockEnv(scene, placeholder, gui=True)
    policy = BoidsPolicy.option(4)

    def fly(code: int) -> bool:
        bullet.step(policy, leader_code=code)
        bullet.chase_camera()
        return not bullet.done

    print("arrow keys steer the leader (left/right: yaw, up/down: pitch); q or Esc stops", file=sys.stderr)
    try:
        path = record_flight(gui_key_events(bullet, 1.0 / args.fps), start, args.max_steps, on_code=fly,
                             name=os.path.splitext(os.path.basename(args.out))[0])
    finally:
        bullet.close()
    path.save(args.out)
    print(f"wrote {args.out} ({len(path)} steps); fly it with: jaxflock simulate --path {args.out}")
    return 0


PPO_FLAGS = ("approach", "training_set", "num_timesteps", "num_envs", "seed", "random_fields", "learning_rate",
             "entropy_cost", "discounting", "reward_scaling", "unroll_length", "batch_size", "num_minibatches",
             "num_updates_per_batch", "episode_length", "sgd_kernel")


def train_config(args):
    """The PPOConfig of ``jaxflock train``: the experiment file's (if any),
    then every flag given on the command line."""
    import dataclasses

    from .learning.ppo import PPOConfig

    changes = {k: getattr(args, k) for k in PPO_FLAGS if getattr(args, k) is not None}
    if args.no_random_starts:
        changes["random_starts"] = False
    if args.hidden is not None:
        changes["policy_hidden_layer_sizes"] = changes["value_hidden_layer_sizes"] = args.hidden
    if args.config is not None:
        from .learning.experiment import load_experiment

        exp = load_experiment(args.config)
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
    from .learning import distributed

    flags = distributed.DistributedConfig(args.coordinator, args.num_processes, args.process_id,
                                          auto=args.distributed)
    try:
        config = flags if flags.requested else distributed.from_environment()
        return distributed.initialize(config, log=lambda line: print(f"jaxflock: {line}", file=sys.stderr, flush=True))
    except distributed.DistributedError as err:
        raise CliError(str(err)) from None


def cmd_train(args) -> int:
    from .learning.run import train

    multi = join_processes(args)
    cfg = train_config(args)
    if args.resume and args.overwrite:
        raise CliError("give --resume or --overwrite, not both")
    result = train(cfg, args.out, resume=args.resume, checkpoint_every=args.checkpoint_every, quiet=args.quiet,
                   overwrite=args.overwrite, seeds=args.seeds)
    if multi:
        import jax

        if jax.process_index() > 0:
            print(f"process {jax.process_index()} of {jax.process_count()}: done ({args.out} is written by process 0)")
            return 0
    if args.seeds > 1:
        print(f"trained {cfg.approach} on set {cfg.training_set}, {args.seeds} seeds in one program: "
              f"{result['drone_steps']:,} drone-steps in {result['seconds']:.0f}s; wrote {args.out}/metrics.csv "
              f"(a column per seed), learning_curve.png and one run per seed")
        print(f"evaluate them with: jaxflock evaluate {' '.join(result['runs'])}")
        return 0
    print(f"trained {cfg.approach} on set {cfg.training_set}: {result['drone_steps']:,} drone-steps in "
          f"{result['seconds']:.0f}s; wrote {args.out}/metrics.csv, learning_curve.png and checkpoints/")
    print(f"run it with: jaxflock simulate --policy {args.out}")
    return 0


def cmd_models(args) -> int:
    from .learning.shipped import MODELS_DIR, read_meta, shipped_models

    names = shipped_models()
    if not names:
        print("no trained models are shipped in this install")
        return 0
    print(f"{'model':16s} {'approach':9s} {'set':6s} {'drone-steps':>12s}  "
          "validation suite: alive, leader distance, score")
    for name in names:
        meta = read_meta(os.path.join(MODELS_DIR, name))
        v = meta.get("validation") or {}
        cells = (f"{v['alive_end']['mean']:.1f}, {v['mean_leader_distance']['mean']:.2f}, {v['score']:.2f}"
                 if v else "-")
        print(f"{name:16s} {meta['config']['approach']:9s} {meta['config']['training_set']:6s} "
              f"{meta.get('drone_steps', 0):>12,}  {cells}")
    print(f"(in {MODELS_DIR}; results: docs/results.md)")
    return 0


LAYOUTS_HEADER = """# Observation layouts

Generated from `jaxflock/approaches.py` by `jaxflock layouts --write docs/observations.md`
(a test checks that this file matches the code). Rows of the leader and of removed drones
are zero; the learner masks them out. Units: world units, steps, radians.

"""


def cmd_layouts(args) -> int:
    from .approaches import observation_tables

    text = LAYOUTS_HEADER + observation_tables()
    if args.write:
        with open(args.write, "w") as fh:
            fh.write(text)
        print(f"wrote {args.write}")
    else:
        print(text, end="")
    return 0


def cmd_make_paths(args) -> int:
    from .paths import make_shipped_paths

    for file in make_shipped_paths(args.out):
        print(f"wrote {file}")
    return 0


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def _attach_dash_values(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``--weights -1,1,1,1,1`` -> ``--weights=-1,1,1,1,1``: argparse takes a
    value that starts with '-' for an option and then reports "expected one
    argument" without the value; attached, the value reaches its check."""
    takes_value = set()
    parsers = [parser]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            parsers += list(action.choices.values())
    for p in parsers:
        for action in p._actions:
            if action.option_strings and action.nargs is None and not isinstance(
                    action, (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._HelpAction)):
                takes_value.update(action.option_strings)
    known = {o for p in parsers for a in p._actions for o in a.option_strings}
    out, i = [], 0
    while i < len(argv):
        tok = argv[i]
        if tok in takes_value and i + 1 < len(argv) and argv[i + 1].startswith("-") and argv[i + 1] not in known:
            out.append(f"{tok}={argv[i + 1]}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def main(argv=None) -> int:
    from .runtime import quiet_cache_warnings

    quiet_cache_warnings()
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = parser.parse_args(_attach_dash_values(parser, argv))
    except SystemExit as stop:  # --help or a bad argument: argparse has printed its line
        return int(stop.code or 0)
    if args.command is None:
        parser.print_help()
        return 2
    from .runtime import enable_compilation_cache

    enable_compilation_cache()
    try:
        return int(args.func(args) or 0)
    except (CliError, ValueError) as err:
        print(f"jaxflock: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except OSError as err:  # a file system fault the checks before could not foresee
        where = f" {err.filename!r}" if getattr(err, "filename", None) else ""
        print(f"jaxflock: error: cannot use{where}: {err.strerror or err}", file=sys.stderr)
        return 2
    except MemoryError:
        print("jaxflock: error: out of memory: use fewer --envs, --drones or --obstacles", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxflock: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
