"""The doubtful cases of issue 34's hostile round, as decided in
docs/design.md: each one either refused with one line naming the value, or
accepted with the meaning written there."""

import dataclasses
import os
import re
import subprocess
import sys

import jax.numpy as jnp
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


def test_adapters_take_reset_options_as_the_apis_do_and_refuse_negative_seeds_in_one_line():
    pz = pytest.importorskip("jaxflock.interop.pettingzoo_env")
    gym = pytest.importorskip("jaxflock.interop.gymnasium_env")
    par = pz.FlockParallelEnv(random_starts=False)
    # PettingZoo's and Gymnasium's API tests pass options of their own: accepted, none understood,
    # so the start is the seed's whatever the options say
    a, _ = par.reset(seed=0, options={"start_step": 100})
    b, _ = par.reset(seed=0)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    central = gym.FlockCentralEnv()
    with pytest.raises(ValueError) as err:  # was gymnasium's own error type
        central.reset(seed=-5)
    one_line(err, "seed", "-5")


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


def test_a_value_flag_given_twice_takes_the_last_and_the_record_says_so(tmp_path):
    # argparse's and POSIX tools' way: a wrapper appends its overrides; what ran is recorded
    import json

    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    argv = ["evaluate", "boids:2", "--rules", "paper", "--rules=avoidance=obstacles", "--scenes", "2", "--steps", "2"]
    out = subprocess.run(
        [sys.executable, "-m", "jaxflock", *argv, "--quiet", "--out", str(tmp_path / "e")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    with open(tmp_path / "e" / "evaluation.json") as fh:
        assert Rules.from_record(json.load(fh)["rules"]) == Rules(avoidance="obstacles")


def test_a_shipped_name_with_a_trailing_slash_is_pointed_at_the_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no directory of that name here
    with pytest.raises(ValueError) as err:
        jaxflock.load_policy("vector1_small/")
    one_line(err, "'vector1_small'", "without the '/'")


# ------------------------------------------ the fourth hostile round (issue 34's fresh round)
def _zero_policy(shape_of):
    from flax import struct

    @struct.dataclass
    class Drawn:
        approach: object = struct.field(pytree_node=False, default=approaches.VECTOR2)

        def act(self, obs, key):
            return jnp.zeros(shape_of(obs))

    return Drawn()


def test_a_policy_is_checked_on_what_it_is_and_what_act_returns():
    env = jaxflock.FlockEnv(jaxflock.Scene.reference(0, n_drones=6), "test")
    state = env.reset()

    class Plain:  # not a pytree
        approach = approaches.VECTOR2

        def act(self, obs, key):
            return jnp.zeros((obs.shape[0], 3))

    for policy, words in (
        (_zero_policy(lambda o: (o.shape[0], 2)), ("act(obs, key)", "(6, 3)", "(6, 2)")),
        (_zero_policy(lambda o: (1, 3)), ("act(obs, key)", "(6, 3)", "(1, 3)")),
        (Plain(), ("pytree",)),
        (None, ("policy None", "act(obs, key)")),
    ):
        with pytest.raises(ValueError) as err:
            env.step(state, policy)
        one_line(err, *words)
    with pytest.raises(ValueError) as err:
        evaluate([("none", None)], Suite.named("test", scenes=2, n_drones=6), steps=2)
    one_line(err, "policy None")
    new, _ = env.step(state, _zero_policy(lambda o: (o.shape[0], 3)))  # the right shape steps
    assert np.all(np.isfinite(np.asarray(new.pos)))


def test_a_factory_that_raises_or_takes_other_arguments_is_named():
    from jaxflock.learning.networks import MLPNetworks, make_networks

    def raising(observation_size, action_size, preprocess_observations_fn):
        raise KeyError("nope")

    def two_arg(observation_size, action_size):
        return MLPNetworks((8,), (8,))(observation_size, action_size)

    for factory, words in ((raising, ("'raising'", "KeyError")), (two_arg, ("'two_arg'", "TypeError"))):
        with pytest.raises(ValueError) as err:
            make_networks(approaches.VECTOR2, factory)
        one_line(err, "network factory", *words)

    @dataclasses.dataclass  # not frozen: unhashable, and still a factory
    class Unhashable:
        width: int = 8

        def __call__(self, observation_size, action_size, preprocess_observations_fn):
            return MLPNetworks((self.width,), (self.width,))(observation_size, action_size, preprocess_observations_fn)

    nets = make_networks(approaches.VECTOR2, Unhashable())
    assert nets.parametric_action_distribution is not None


@pytest.mark.parametrize(
    "record, words",
    [
        (None, ("dict of settings", "NoneType")),
        ("vector1", ("dict of settings", "str")),
        ({"approach": "vector1", "start_box": 5}, ("start_box",)),
        ({"approach": "vector1", "policy_hidden_layer_sizes": 64}, ("policy_hidden_layer_sizes",)),
        ({"approach": "vector1", "training_set": ["small"]}, ("training set",)),
    ],
)
def test_a_bad_record_or_setting_is_one_line(record, words):
    from jaxflock.learning import PPOConfig

    with pytest.raises(ValueError) as err:
        if isinstance(record, dict) and "training_set" in record:
            PPOConfig(**record)
        else:
            PPOConfig.from_json(record)
    one_line(err, *words)


def test_a_runs_own_config_json_reads_back():
    from jaxflock.learning import PPOConfig
    from jaxflock.learning.config import config_json

    cfg = PPOConfig(approach="vector1", num_envs=8, batch_size=8)
    assert PPOConfig.from_json(config_json(cfg)) == cfg


def test_random_starts_need_a_path_longer_than_min_remaining():
    from jaxflock.learning import PPOConfig
    from jaxflock.learning.ppo import build_env_params

    with pytest.raises(ValueError) as err:
        build_env_params(PPOConfig(approach="vector1", num_envs=2, batch_size=2, min_remaining=10**7))
    one_line(err, "min_remaining (10,000,000)", "shortest path")
    pz = pytest.importorskip("jaxflock.interop.pettingzoo_env")
    # the adapters' episodes: a scene whose path is shorter than the default min_remaining (500)
    from jaxflock.sim.paths import LeaderPath

    test = LeaderPath.load("test")
    short = dataclasses.replace(test, codes=test.codes[:400], name="short")
    with pytest.raises(ValueError) as err:
        pz.FlockParallelEnv(path=short)
    one_line(err, "min_remaining (500)", "shortest path's length")
    # without random starts the path's length does not matter
    build_env_params(PPOConfig(approach="vector1", num_envs=2, batch_size=2, min_remaining=10**7, random_starts=False))


def test_the_vector_env_checks_its_counts():
    gym = pytest.importorskip("jaxflock.interop.gymnasium_env")
    scene = jaxflock.Scene.reference(0, n_drones=6)
    for kwargs, words in (
        (dict(num_swarms=True), ("num_swarms", "True")),
        (dict(num_swarms=2.5), ("num_swarms", "2.5")),
        (dict(scenes=scene, path="test", n_drones=30), ("n_drones=30", "[6]")),
    ):
        with pytest.raises(ValueError) as err:
            gym.FlockVectorEnv(**kwargs)
        one_line(err, *words)
    assert gym.FlockVectorEnv(scenes=scene, path="test", num_swarms=2.0).num_envs == 10  # an integral float counts


def test_the_parity_harness_checks_its_arguments_and_defaults_to_the_precisions_tolerance():
    import jax

    from jaxflock.parity.compare import replay, replay_statistical, replay_windows

    scene = jaxflock.Scene.reference(0, n_drones=6)
    policy = jaxflock.BoidsPolicy.option(2)
    for call, words in (
        (lambda: replay_windows(scene, "test", policy, window=10, steps=0), ("steps", "0")),
        (lambda: replay_windows(scene, "test", policy, window=10, steps=5, tolerance=float("nan")), ("tolerance",)),
        (lambda: replay(scene, "test", policy, steps=5, tolerance=-1), ("tolerance", "-1")),
        (lambda: replay_windows(scene, "test", policy, window=10, steps=5, key=5), ("key", "PRNG")),
        (lambda: replay_statistical(3, policy, steps=5), ("suite",)),
    ):
        with pytest.raises(ValueError) as err:
            call()
        one_line(err, *words)
    # float32: the default tolerance is float32's (1e-3), so correct engines agree
    report = replay_windows(jaxflock.Scene.reference(750), "test", policy, window=10, steps=20)
    assert report.tolerance == 1e-3 and report.agree, report.max_window_position_error
    with jax.enable_x64(True):
        assert replay_windows(scene, "test", policy, window=10, steps=10).tolerance == 1e-6


def test_a_rules_record_with_an_unknown_field_is_refused():
    with pytest.raises(ValueError) as err:
        Rules.from_record({"contacts": "boxes", "bogus": 1})
    one_line(err, "bogus")
    assert Rules.from_record(Rules.paper().as_dict()) == Rules.paper()


def test_a_suite_checks_reference_and_takes_one_path():
    with pytest.raises(ValueError) as err:
        Suite(name="test", reference="yes")
    one_line(err, "reference")
    assert Suite(name="test", paths="test").paths == ("test",)


def test_the_rules_help_names_every_field_and_value():
    from jaxflock.sim.rules import _FIELDS

    out = subprocess.run(
        [sys.executable, "-m", "jaxflock", "evaluate", "--help"],
        capture_output=True,
        text=True,
        env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3", COLUMNS="2000"),
        timeout=300,
    )
    text = " ".join(out.stdout.split())
    for field, values in _FIELDS.items():  # what Rules.parse takes, each field's values in any order
        listed = re.search(rf"{field}=([a-z|-]+)", text)
        assert listed and set(listed.group(1).split("|")) == set(values), (field, values)


def test_a_float64_replay_records_that_the_step_kernel_did_not_run(tmp_path):
    import json

    out = tmp_path / "r"
    argv = ["replay", "--drones", "6", "--obstacles", "50", "--steps", "6", "--resync", "3", "--step-kernel"]
    proc = subprocess.run(
        [sys.executable, "-m", "jaxflock", *argv, "--quiet", "--out", str(out)],
        capture_output=True,
        text=True,
        env=dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3"),
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "float32 only" in proc.stderr
    with open(out / "parity_report.json") as fh:
        assert json.load(fh)["step_kernel"] is False


# ------------------------------------------------------ the second fresh round's finds
def test_switches_take_booleans_only(tmp_path):
    from jaxflock.learning import PPOConfig
    from jaxflock.learning.run import train

    mine = dataclasses.replace(approaches.VECTOR2, name="switchy", description="a copy")
    jaxflock.register_approach(mine)
    for call, words in (
        (lambda: jaxflock.register_approach(dataclasses.replace(mine, description="two"), replace="no"), ("replace",)),
        (
            lambda: jaxflock.FlockEnv(jaxflock.Scene.reference(0, n_drones=6), "test", neighbour_list="no"),
            ("neighbour_list",),
        ),
        (
            lambda: train(
                PPOConfig(approach="vector2", num_envs=2, batch_size=2), str(tmp_path / "r"), overwrite="false"
            ),
            ("overwrite",),
        ),
    ):
        with pytest.raises(ValueError) as err:
            call()
        one_line(err, *words, "'")
    assert approaches.get("switchy").description == "a copy"  # not replaced by the refused call
    assert not (tmp_path / "r").exists()


def test_a_recorded_name_is_never_a_registered_ones_for_another_value():
    from jaxflock.learning import PPOConfig
    from jaxflock.learning.networks import MLPNetworks

    def my(before, after, kinds, params):
        return jnp.zeros(after.pos.shape[:1])

    for name in ("spec5", "comfort"):
        my.name = name
        with pytest.raises(ValueError) as err:
            PPOConfig(approach="vector2", reward=my).to_json()
        one_line(err, repr(name), "registered")

    def mlp_like(observation_size, action_size, preprocess_observations_fn):
        return MLPNetworks((8,), (8,))(observation_size, action_size, preprocess_observations_fn)

    mlp_like.name = "mlp:silu:gaussian"
    with pytest.raises(ValueError) as err:
        PPOConfig(approach="vector2", network_factory=mlp_like).to_json()
    one_line(err, "mlp:silu:gaussian", "MLPNetworks")


def test_a_parametrisation_mismatch_names_both(tmp_path):
    from jaxflock.learning.checkpoint import network_of
    from jaxflock.learning.networks import MLPNetworks

    record = {"policy_hidden_layer_sizes": [8], "value_hidden_layer_sizes": [8]}  # no network key: tanh
    with pytest.raises(ValueError) as err:
        network_of(record, MLPNetworks((8,), (8,)))
    one_line(err, "'tanh'", "'gaussian'")


def test_a_description_is_one_line_and_a_rule_may_observe_nothing():
    with pytest.raises(ValueError) as err:
        dataclasses.replace(approaches.VECTOR2, name="two_lines", description="two\nlines")
    one_line(err, "one line")
    # an approach with no features is a rule (formation is one); learning refuses it where it enters
    rule = dataclasses.replace(approaches.VECTOR2, name="blind", features=())
    assert rule.obs_size == 0
