"""What several commands share once their arguments are parsed: the policy
and scenes the flags name, the checks before a run, and number formatting.

Imported by the command modules only (it imports JAX), after ``main`` has
set up logging and the compilation cache.
"""

from __future__ import annotations

import os
import sys

import jax

from ..outputs import check_output_dir
from ..sim.dynamics import KIND_NAMES
from ..sim.memory import check_fits
from ..sim.paths import LeaderPath, check_path_safety
from ..sim.scene import Scene, WorldConfig
from ..task import approaches
from ..task.policies import BoidsPolicy
from .args import CliError

#: The removal kinds in the order the tables print them (floor/obstacle/drone).
REMOVAL_KINDS: tuple[str, ...] = tuple(KIND_NAMES[1:])


def check_result_dir(out: str, files) -> None:
    """``outputs.check_output_dir``, and no results written into a training run
    or a model directory (``--policy RUN --out RUN`` would mix a simulation's
    files into the run's)."""
    check_output_dir(out, files)
    for marker, what in (("checkpoints", "a training run"), ("policy.npz", "a model")):
        if os.path.exists(os.path.join(out, marker)):
            raise CliError(f"--out {out!r} is {what} directory: write the results somewhere else")


def resolve_policy(args):
    """The policy object and a label from --approach/--option/--weights/--policy."""
    if args.approach is not None:
        approaches.get(args.approach)  # names an unknown approach
    if args.policy is not None:
        if args.option is not None or args.weights is not None:
            raise CliError(
                "--policy names the policy (a trained network or the formation rule): drop --option/--weights"
            )
        if args.policy.partition(":")[0] == "formation":  # the rule, not a trained network
            from ..results.evaluation import parse_policy

            if args.approach not in (None, "formation"):
                raise CliError(f"--policy {args.policy} is the formation rule: drop --approach {args.approach}")

            try:
                policy = parse_policy(args.policy)
            except ValueError as err:
                raise CliError(str(err)) from None
            args.approach = policy.approach.name
            return policy, f"formation rule {args.policy}"
        # only here: the trained-policy loader imports orbax (about a second), which a boids run never needs
        from ..learning.shipped import load

        policy = load(args.policy, approach=args.approach)
        args.approach = policy.approach.name
        return policy, f"{policy.approach} policy {os.path.basename(os.path.normpath(args.policy))}"
    args.approach = args.approach or "boids"
    if args.approach == "formation":
        raise CliError("the formation rule runs as --policy formation[:gains], not --approach formation")
    if args.approach != "boids":
        raise CliError(f"approach {args.approach!r} needs a trained policy: pass --policy RUN_DIR")
    if args.weights is not None and args.option is not None:
        raise CliError("give --option or --weights, not both")
    if args.weights is not None:
        return BoidsPolicy.custom(args.weights), "boids custom " + ",".join(f"{w:g}" for w in args.weights)
    option = 4 if args.option is None else args.option
    return BoidsPolicy.option(option), f"boids option {option}"


def world_config(args) -> WorldConfig:
    changes = {k: v for k, v in (("speed", args.speed), ("perception_radius", args.radius)) if v is not None}
    return WorldConfig(**changes)


def build_scenes(args, path):
    """E scenes: the reference layout, or random layouts cleared around the path."""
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


def check_suite(suite, args) -> None:
    """Refuse a suite that will not fit in memory, or whose path is unsafe
    (start under the floor or in a reference obstacle, or under the floor later)."""
    envs = suite.scenes + int(suite.reference)
    check_fits(envs, suite.n_drones, suite.obstacles, scenes=envs)
    if getattr(args, "allow_unsafe_path", False):
        return
    scene = Scene.reference(suite.obstacles if suite.reference else 0, n_drones=suite.n_drones)
    for p in suite.paths:
        check_path_safety(LeaderPath.load(p), scene)


def fmt(value, std=None, digits=2) -> str:
    if value is None:
        return "-"
    text = f"{value:.{digits}f}"
    if std is not None:
        text += f" +- {std:.{digits}f}"
    return text


def print_rules_note(policy: str, rules) -> None:
    """One line when a trained policy runs under rules other than its training's."""
    from ..learning.shipped import trained_rules

    trained = trained_rules(policy)
    if trained is not None and trained != rules.name:
        print(f"note: {policy} was trained under rules {trained}; this ran under rules {rules.name}")


def step_kernel_that_runs(args, precision: str = "float32") -> bool:
    """Whether ``--step-kernel`` will run, so a record says what ran: the
    kernel is float32 only (a float64 run steps in JAX, said in one stderr
    line), and one that cannot be built has said so when it was loaded."""
    if not getattr(args, "step_kernel", False):
        return False
    if precision != "float32":
        print(
            "jaxflock: the step kernel runs in float32 only: this float64 run steps in JAX "
            "(recorded as step_kernel: false)",
            file=sys.stderr,
        )
        return False
    from ..native import step_kernel

    return bool(step_kernel.available())
