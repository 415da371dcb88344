"""jaxflock's paper rules against the paper's own code, step by step (experiments/paper_code.py,
docs/paper_code.md).

Needs a checkout of ``felixgriebel/ML_Improved_flocking_for_dronesa`` named by the environment
variable JAXFLOCK_PAPER_CODE; skipped otherwise. The paper's world runs with three fixes that
touch none of its code: g = 0, drone bodies that take no contact impulses, and every drone
starting with v = speed * d. Without them its drones' bodies sink 0.00017 per step (or are pushed
out of each other) before their reset, and its first alignment reads v = (1, 1, 0): the engines
part at step 1 (the last test shows it).
"""

import importlib.util
import os
import pathlib

import numpy as np
import pytest

pytestmark = pytest.mark.slow

HARNESS = pathlib.Path(__file__).resolve().parent.parent / "experiments" / "paper_code.py"
FIXES = ("gravity", "velocity", "push")
#: Float64 rounding grows e-fold about every 20 steps and passes 1e-9 after 179 (option 3) to 265
#: (option 4) steps from the reference starts; the first removals come at 217, 76, 160 and 392.
STEPS = 150


@pytest.fixture(scope="module")
def harness():
    paper = os.environ.get("JAXFLOCK_PAPER_CODE")
    if not paper:
        pytest.skip("JAXFLOCK_PAPER_CODE is not set: name a checkout of felixgriebel/ML_Improved_flocking_for_dronesa")
    if not os.path.isfile(os.path.join(paper, "main_orig.py")):
        pytest.skip(f"JAXFLOCK_PAPER_CODE={paper!r} has no main_orig.py: not a checkout of the paper's code")
    pytest.importorskip("pybullet")
    spec = importlib.util.spec_from_file_location("paper_code", HARNESS)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.PAPER = paper
    return module


@pytest.fixture(scope="module")
def codes():
    from jaxflock.sim.paths import load_path

    return load_path("test").codes


def _run(pc, codes, option, steps, fixes=FIXES, starts=None):
    from jaxflock.task.policies import BOIDS_OPTIONS

    starts = pc.member_starts(0) if starts is None else starts
    return pc.paper_run(pc.PAPER, starts, BOIDS_OPTIONS[option], codes, steps, fixes), starts


def _lockstep(pc, run, starts, option, rules="paper", **kw):
    import jaxflock

    with pc.x64():
        return pc.lockstep(pc.jax_env(starts, rules), jaxflock.BoidsPolicy.option(option), run, **kw)


@pytest.mark.parametrize("option", [1, 2, 3, 4])
def test_the_engines_agree_step_by_step_from_the_reference_starts(harness, codes, option):
    run, starts = _run(harness, codes, option, STEPS)
    assert run["steps"] == STEPS and np.array_equal(run["pos"][0], starts)
    found = _lockstep(harness, run, starts, option, tol=1e-9)
    assert found["events"] == [], found["events"][:1]
    assert found["agreed_steps"] == STEPS and found["max_error"] < 1e-9


@pytest.mark.parametrize("draw, option, lost", [(1, 1, False), (9, 2, True)])
def test_the_engines_agree_through_early_removals_of_other_start_draws(harness, codes, draw, option, lost):
    # draw 1: members removed at steps 26 and 40; draw 9: the leader in a member's box at step 105
    run, starts = _run(harness, codes, option, 150, starts=harness.member_starts(draw))
    assert (~run["alive"][-1]).sum() > 0 and bool(~run["alive"][-1, 0]) == lost
    found = _lockstep(harness, run, starts, option, tol=1e-9)
    assert found["events"] == [], found["events"][:1]
    assert found["agreed_steps"] == run["steps"] == (105 if lost else 150)


@pytest.mark.xfail(
    strict=True, reason="paper keeps the boxes as built (contacts=boxes) until its tables are regenerated"
)
def test_static_boxes_as_the_paper_world_has_them(harness, codes):
    # docs/paper_code.md: every stepSimulation grows each broadphase box by 0.02, static ones too; at step 576
    # of option 3 member 1 passes 0.007 outside obstacle 581's cube and the paper's code removes it
    run, starts = _run(harness, codes, 3, 580)
    found = _lockstep(harness, run, starts, 3, tol=1e-9, window=50, max_events=1)
    assert found["events"] == [], found["events"][:1]


def test_the_stepped_boxes_switch_is_the_paper_worlds(harness, codes):
    # the same 580 steps under contacts=boxes-stepped (the paper's rules with the static boxes 0.02
    # larger): member 1's removal at step 576 is made in both engines
    run, starts = _run(harness, codes, 3, 580)
    rules = "contacts=boxes-stepped,removal=one-sided,update=sequential,leader=exposed,avoidance=bodies"
    found = _lockstep(harness, run, starts, 3, rules, tol=1e-9, window=50, max_events=1)
    assert found["events"] == [], found["events"][:1]
    assert (~run["alive"][-1]).sum() > 0  # the removal the switch decides happened


def test_the_check_fails_on_a_perturbed_drone(harness, codes):
    run, starts = _run(harness, codes, 4, 20)
    run["pos"][12, 7, 1] += 1e-7  # the paper's record of drone 7 after step 12, moved by 1e-7
    found = _lockstep(harness, run, starts, 4, tol=1e-9)
    assert [(e["step"], e["drone"], e["what"]) for e in found["events"]] == [(12, 7, "position")]
    assert found["agreed_steps"] == 11 and abs(found["events"][0]["error"] - 1e-7) < 1e-9
    flipped = {k: run[k][5].copy() for k in ("pos", "dir", "alive", "kind")}
    flipped["alive"][3] = False
    same = {k: run[k][5] for k in ("pos", "dir", "alive", "kind")}
    assert harness.first_difference(flipped, same)["what"] == "alive"
    assert harness.first_difference(same, same) is None


def test_the_paper_as_is_parts_at_step_one_by_its_gravity(harness, codes):
    run, starts = _run(harness, codes, 4, 3, fixes=())
    found = _lockstep(harness, run, starts, 4, tol=1e-9)
    first = found["events"][0]
    assert first["step"] == 1 and 1e-8 < first["error"] < 1e-5  # bodies 0.00017 low in its avoidance sum
