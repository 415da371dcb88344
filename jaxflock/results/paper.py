"""The paper's Table 2 and the lines printed beside it: where its figures
come from, under each rule set."""

from __future__ import annotations

from ..sim.rules import DEFAULT, PAPER, Rules

#: The paper's Table 2 (SPEC 6): boids option -> (alive of 30, update ms, leader distance).
PAPER_TABLE2 = {1: (10, 0.14, 7.53), 2: (10, 0.13, 8.58), 3: (12, 0.13, 16.51), 4: (16, 0.19, 6.88)}


#: What each avoidance mode steers away from, in words.
AVOIDING = {"obstacles": "obstacles", "drones": "obstacles and drones", "bodies": "obstacles, drones and floor bodies"}
#: Under the default rules, the one line beside the paper's Table 2 (docs/results.md).
PAPER_GAP_NOTE = (
    "the paper's figures come from its own rules (one-sided box contacts, sequential update, "
    "leader exposed, the floor bodies avoided too; --rules paper) and its own, unpublished path"
)
PAPER_PATH_NOTE = "the paper's figures come from its own, unpublished path: compare in distribution only"


def paper_note(rules: Rules) -> str:
    """The one line beside the paper's Table 2 under ``rules``."""
    if rules == DEFAULT:
        return PAPER_GAP_NOTE
    if rules == PAPER:
        return PAPER_PATH_NOTE
    return (
        f"the paper's figures come from all of its rules (--rules paper) and its own path; "
        f"this run switches only {rules.name}"
    )


def describe_rules(rules: Rules) -> str:
    return (
        f"{rules.contacts} contacts, removal {rules.removal}, {rules.update} update, leader {rules.leader}, "
        f"avoiding {AVOIDING[rules.avoidance]}"
    )


def paper_figures(name: str) -> tuple | None:
    """The paper's Table 2 row of ``boids:K``, else None."""
    kind, _, rest = name.partition(":")
    if kind == "boids" and rest.isdigit():
        return PAPER_TABLE2.get(int(rest))
    return None
