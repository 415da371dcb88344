"""The doubtful cases of issue 34's hostile round, as decided in
docs/design.md: each one either refused with one line naming the value, or
accepted with the meaning written there."""

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest

import jaxflock
from jaxflock.results.evaluation import Suite, evaluate
from jaxflock.sim.rules import Rules
from jaxflock.task import approaches

V1 = approaches.VECTOR1


def one_line(excinfo, *words):
    text = str(excinfo.value)
    assert "\n" not in text and all(w in text for w in words), text


@pytest.mark.parametrize("name", ["boids:2", "../evil", "formation:spacing=2", "a b", "2fast", "x/y"])
def test_an_approach_name_must_be_a_command_line_handle(name):
    with pytest.raises(ValueError) as err:
        dataclasses.replace(V1, name=name)
    one_line(err, repr(name), "letters")


def test_approach_names_that_are_handles_pass():
    for name in ("mine", "my_vector-2", "V1b"):
        assert dataclasses.replace(V1, name=name).name == name


def test_a_box_wider_than_float32_is_refused_and_an_unbounded_rule_box_kept():
    with pytest.raises(ValueError) as err:
        dataclasses.replace(V1, name="wide", action_low=-1e308, action_high=1e308)
    one_line(err, "float32", "1e+308")
    # finite in float32: the widest box that still maps the policy's [-1, 1]
    box = dataclasses.replace(V1, name="wide", action_low=-1e38, action_high=1e38)
    from jaxflock.learning.networks import to_action_box

    u = np.asarray(to_action_box(box, np.float32([-1.0, 0.0, 1.0])))
    assert np.all(np.isfinite(u)) and u[0] < 0 < u[2]
    # the formation rule's [0, inf] gain box is a rule's, not a learner's: it stays
    assert approaches.get("formation").action_high == float("inf")


def test_a_rule_with_no_observation_is_refused_by_every_learning_environment():
    from jaxflock.learning import PPOConfig
    from jaxflock.learning.training_env import RLConfig

    for make in (lambda: RLConfig(approach="formation"), lambda: PPOConfig(approach="formation")):
        with pytest.raises(ValueError) as err:
            make()
        one_line(err, "'formation'", "nothing to learn")
    pz = pytest.importorskip("jaxflock.interop.pettingzoo_env")
    with pytest.raises(ValueError) as err:
        pz.FlockParallelEnv("formation")
    one_line(err, "'formation'", "nothing to learn")


@pytest.mark.parametrize("value", [-1, 0, "2", float("nan"), True])
def test_adapter_reward_scaling_is_a_positive_number(value):
    pz = pytest.importorskip("jaxflock.interop.pettingzoo_env")
    with pytest.raises(ValueError) as err:
        pz.FlockParallelEnv(reward_scaling=value)
    one_line(err, "reward_scaling")


def test_adapters_refuse_reset_options_and_negative_seeds_in_one_line():
    pz = pytest.importorskip("jaxflock.interop.pettingzoo_env")
    gym = pytest.importorskip("jaxflock.interop.gymnasium_env")
    par = pz.FlockParallelEnv(random_starts=False)
    with pytest.raises(ValueError) as err:
        par.reset(seed=0, options={"start_step": 100})
    one_line(err, "start_step", "no options")
    par.reset(seed=0, options={})  # an empty dict asks for nothing
    central = gym.FlockCentralEnv()
    with pytest.raises(ValueError) as err:  # was gymnasium's own error type
        central.reset(seed=-5)
    one_line(err, "seed", "-5")
    with pytest.raises(ValueError) as err:
        central.reset(seed=1, options={"start_step": 5})
    one_line(err, "start_step")


def test_evaluate_takes_a_dict_and_a_suite_name_and_checks_its_seed():
    suite = Suite.named("test", scenes=2, n_drones=6)
    policy = jaxflock.BoidsPolicy.option(2)
    as_pairs = evaluate([("b", policy)], suite, steps=3)
    as_dict = evaluate({"b": policy}, suite, steps=3)
    assert as_pairs.results[0].per_scene == as_dict.results[0].per_scene
    by_name = evaluate([("b", policy)], "validation", steps=2)
    assert by_name.suite == Suite.named("validation")
    for bad, words in (
        (dict(seed=-1), ("seed", "-1")),
        (dict(seed="0"), ("seed",)),
        (dict(suite=3), ("suite",)),
        (dict(policies=[policy]), ("(name, policy) pairs",)),
    ):
        kwargs = dict(policies=[("b", policy)], suite=suite, steps=2)
        kwargs.update(bad)
        with pytest.raises(ValueError) as err:
            evaluate(**kwargs)
        one_line(err, *words)


def test_rules_parse_takes_a_rules_value_as_itself():
    assert Rules.parse(Rules.paper()) is not None and Rules.parse(Rules.paper()) == Rules.paper()
    with pytest.raises(ValueError) as err:
        Rules.parse(3)
    one_line(err, "rules")


def test_a_value_flag_given_twice_is_refused(tmp_path):
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    argv = ["evaluate", "boids:2", "--rules", "paper", "--rules=default", "--scenes", "2", "--steps", "2"]
    out = subprocess.run(
        [sys.executable, "-m", "jaxflock", *argv, "--out", str(tmp_path / "e")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    lines = [line for line in out.stderr.strip().splitlines() if line.strip()]
    assert out.returncode == 2 and len(lines) == 1, out.stderr
    assert "--rules given more than once ('paper', then 'default')" in lines[0]
    assert not (tmp_path / "e").exists()


def test_a_shipped_name_with_a_trailing_slash_is_pointed_at_the_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no directory of that name here
    with pytest.raises(ValueError) as err:
        jaxflock.load_policy("vector1_small/")
    one_line(err, "'vector1_small'", "without the '/'")
