"""What every command's parser shares: the one-line error, the argument
types, the scene and policy argument groups, and the fix-up of option values
that start with '-'.

Imported by ``jaxflock.cli`` itself, so it imports nothing heavy at its top:
``weight_list`` imports the policies module only when it parses; the other
types check through the light ``jaxflock.checks``.
"""

from __future__ import annotations

import argparse
import re

from .. import checks
from ..sim.rules import UPDATES, Rules


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


class Parser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line (no usage dump)."""

    def error(self, message):
        # "argument --seed: --seed must be ..." -> "--seed must be ...": the check names the flag already
        message = re.sub(r"^argument (\S+): \1 ", r"\1 ", message)
        self.exit(2, f"jaxflock: error: {message} (see {self.prog} --help)\n")


# ----------------------------------------------------------- argument types
# Each parses the text and hands the value to jaxflock.checks, the rule the
# dataclasses and recipe files use too.
def int_at_least(minimum: int, what: str, maximum: int = checks.MAX_COUNT):
    return checks.flag(what, checks.integer, minimum=minimum, maximum=maximum)


def seed_flag(what: str = "--seed"):
    return checks.flag(what, checks.seed)


#: PPOConfig fields that ``train`` takes as ``--field-name`` flags of their own
#: (one list: the parser adds them, ``train_config`` reads them).
HYPERPARAMETER_FLAGS = (
    "learning_rate",
    "entropy_cost",
    "discounting",
    "reward_scaling",
    "unroll_length",
    "batch_size",
    "num_minibatches",
    "num_updates_per_batch",
    "episode_length",
)


def ppo_flag(what: str, field: str):
    """The type of a ``train`` flag: PPOConfig's own check of ``field``."""

    def parse(text: str):
        from ..learning.config import FIELD_CHECKS  # at parse time: config imports the approaches (jax)

        return checks.flag(what, FIELD_CHECKS[field])(text)

    return parse


def length(what: str):
    """A world length flag (--speed, --radius): the scene's own check."""

    def parse(text: str):
        from ..sim.scene import check_length  # at parse time: scene imports jax

        return checks.flag(what, check_length)(text)

    return parse


def weight_list(text: str) -> tuple[float, ...]:
    from ..task.policies import check_weights  # at parse time: policies imports jax

    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"weights must be 5 comma-separated numbers, got {text!r}") from None
    try:
        return tuple(check_weights(values))
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def drone_steps(text: str) -> int:
    return checks.flag("--steps", checks.integer, minimum=1, maximum=10**15)(text)


def layer_sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(checks.parse_number("--hidden", v) for v in text.split(","))
        return checks.sizes("--hidden", sizes)
    except checks.SettingError as err:
        raise argparse.ArgumentTypeError(f"{err} (comma-separated sizes like 64,64)") from None


def boids_option(text: str) -> int:
    if text not in {"1", "2", "3", "4"}:
        raise argparse.ArgumentTypeError(f"unknown boids option {text!r}: use 1, 2, 3 or 4")
    return int(text)


# ----------------------------------------------------------- argument groups
def add_scene_args(p: argparse.ArgumentParser):
    g = p.add_argument_group("scene")
    g.add_argument(
        "--obstacles",
        type=int_at_least(0, "--obstacles"),
        default=750,
        help="sphere obstacles in the field (default 750)",
    )
    g.add_argument(
        "--drones", type=int_at_least(2, "--drones"), default=30, help="swarm size N, leader included (default 30)"
    )
    g.add_argument(
        "--path", default="test", help="leader path: train_1, train_2, train_3, test, or a .json file (default test)"
    )
    g.add_argument(
        "--envs",
        type=int_at_least(1, "--envs"),
        default=1,
        help="environments run at once; more than 1 uses random starts and fields (default 1)",
    )
    g.add_argument(
        "--layout",
        choices=("reference", "random"),
        default=None,
        help="reference: the paper's layout; random: from --seed (default: reference for 1 env, random for more)",
    )
    g.add_argument("--seed", type=seed_flag(), default=0, help="seed of random layouts and policies")
    g.add_argument("--steps", type=int_at_least(1, "--steps"), default=None, help="stop after this many steps")
    g.add_argument("--speed", type=length("--speed"), default=None, help="units per step (default 0.1)")
    g.add_argument("--radius", type=length("--radius"), default=None, help="perception radius R (default 5.0)")
    g.add_argument(
        "--allow-unsafe-path",
        action="store_true",
        help="fly a path that starts under the floor or inside an obstacle, or leaves the world (refused by default)",
    )


STEP_KERNEL_HELP = (
    "step with jaxflock's CPU step kernel (faster on CPU; the same dynamics to float32 rounding, "
    "so another draw of a chaotic flock, not bit for bit; recorded in the outputs)"
)


def add_kernel_args(p: argparse.ArgumentParser):
    p.add_argument("--step-kernel", action="store_true", help=STEP_KERNEL_HELP)


def _rules_flag(text: str) -> Rules:
    try:
        return Rules.parse(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def add_rules_args(p: argparse.ArgumentParser, default: str | None = "default"):
    g = p.add_argument_group("rules (docs/rules.md)")
    g.add_argument(
        "--rules",
        type=_rules_flag,
        default=None if default is None else Rules.parse(default),
        metavar="RULES",
        help="default (SPEC 3: sphere contacts, both removed, synchronous, leader protected, avoiding obstacles "
        "and drones), paper (SPEC 7: the paper's code: one-sided box contacts, sequential, leader exposed, "
        "avoiding every body), or field=value pairs joined by ',' of contacts=spheres|boxes|boxes-stepped, "
        "removal=both|one-sided, update=synchronous|sequential, leader=protected|exposed, "
        "avoidance=obstacles|drones|bodies" + ("" if default else " (default: the recipe's)"),
    )
    g.add_argument("--update", choices=UPDATES, default=None, help="the update order, over the one --rules gives")


def rules_of(args, base: Rules | None = None) -> Rules:
    """The rule set the flags name (``--update`` over ``--rules``, over ``base``)."""
    rules = args.rules if args.rules is not None else (base if base is not None else Rules())
    return rules if args.update is None else rules.with_update(args.update)


def add_policy_args(p: argparse.ArgumentParser):
    g = p.add_argument_group("policy")
    g.add_argument(
        "--approach",
        default=None,
        help="boids (default), or with --policy the trained approach (checked against the checkpoint)",
    )
    g.add_argument("--option", type=boids_option, default=None, help="boids weight option 1-4 (SPEC 4; default 4)")
    g.add_argument(
        "--weights",
        type=weight_list,
        default=None,
        help="custom boids weights ali,coh,sep,lead,avo (e.g. 0.4,0.8,0.2,0.5,0.6)",
    )
    g.add_argument(
        "--policy",
        default=None,
        help="a trained policy (a shipped model, a run directory or checkpoint), or formation[:gains] (the formation rule)",
    )


def attach_dash_values(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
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
            if (
                action.option_strings
                and action.nargs is None
                and not isinstance(
                    action, (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._HelpAction)
                )
            ):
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
