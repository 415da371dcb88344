"""Evaluation suites (SPEC 6.1): intervals by hand, suites against their
definition, batched suite runs against one-scene runs, the leader flying
every shipped path to its end."""

import jax
import numpy as np
import pytest

import jaxflock
from jaxflock.results import evaluation
from jaxflock.results.evaluation import Suite, mean_ci, paired, parse_policy
from jaxflock.sim.paths import SHIPPED


def test_mean_ci_by_hand():
    # [1, 2, 3, 4]: mean 2.5, s = sqrt(5/3) = 1.290994, t(0.975, 3) = 3.182446
    c = mean_ci([1, 2, 3, 4])
    half = 3.182446 * 1.290994 / 2
    assert c["mean"] == 2.5 and c["n"] == 4
    assert c["ci_low"] == pytest.approx(2.5 - half, abs=1e-5) and c["ci_high"] == pytest.approx(2.5 + half, abs=1e-5)
    one = mean_ci([7.0])
    assert one["mean"] == 7.0 and one["ci_low"] is None
    assert mean_ci([None, 3.0, 5.0])["n"] == 2  # missing values are left out


def test_paired_difference_and_verdict_by_hand():
    a, b = [5, 6, 7, 8], [4, 4, 6, 6]  # differences 1, 2, 1, 2: mean 1.5, s = 0.57735
    p = paired(a, b)
    half = 3.182446 * 0.57735 / 2
    assert p["mean"] == 1.5 and p["ci_low"] == pytest.approx(1.5 - half, abs=1e-5)
    assert p["verdict"] == "above 0"
    assert paired(b, a)["verdict"] == "below 0"
    assert paired([1, 2, 3], [2, 1, 3])["verdict"] == "contains 0"
    assert paired([1, None, 3], [0, 5, 1])["n"] == 2  # a scene missing in one policy is dropped


def test_suite_scenes_follow_the_documented_key_stream():
    suite = Suite.named("test", scenes=3)
    scenes, paths = suite.build()
    assert suite.scene_keys() == [None, 10_000, 10_001, 10_002]
    ref = jaxflock.Scene.reference(750)
    np.testing.assert_array_equal(scenes[0].centres, ref.centres)
    traj = jaxflock.load_path("test").trajectory()
    for k in range(3):
        own = jaxflock.Scene.random(jax.random.PRNGKey(10_000 + k), 750, clear_path=traj)
        np.testing.assert_array_equal(scenes[k + 1].starts, own.starts)
        np.testing.assert_array_equal(scenes[k + 1].centres, own.centres)
    assert {p.name for p in paths} == {"test"}
    val = Suite.named("validation", scenes=4)
    assert not val.reference and val.scene_keys() == [20_000, 20_001, 20_002, 20_003]
    assert [p.name for p in val.build()[1]] == ["train_1", "train_2", "train_3", "train_1"]
    # no validation or test key is a key a training seed can be
    assert evaluation.MAX_TRAINING_SEED < min(evaluation.KEY_BASE.values())


def test_batched_suite_equals_each_scene_run_alone():
    suite = Suite.named("test", obstacles=250, scenes=2, n_drones=8)
    policy = jaxflock.BoidsPolicy.option(2)
    ev = evaluation.evaluate([("boids:2", policy)], suite, steps=300)
    scenes, paths = suite.build()
    for row, scene, path in zip(ev.results[0].per_scene, scenes, paths):
        alone = jaxflock.FlockEnv(scene, path).rollout(policy, steps=300).per_env()[0]
        assert row["alive_end"] == alone["alive_end"] and row["steps"] == alone["steps"] == 300
        assert row["collisions"] == alone["collisions"]
        assert row["mean_leader_distance"] == pytest.approx(alone["mean_leader_distance"], rel=1e-5)
    j = ev.to_json()
    assert j["policies"][0]["reference"]["steps"] == 300 and j["policies"][0]["paired_vs_baseline"] is None


def test_paired_comparison_uses_the_same_scenes():
    suite = Suite.named("test", obstacles=250, scenes=3, n_drones=8)
    ev = evaluation.evaluate(
        [("boids:3", parse_policy("boids:3")), ("boids:4", parse_policy("boids:4"))],
        suite,
        baseline="boids:4",
        steps=200,
    )
    p = ev.paired_vs_baseline("boids:3")
    a = [r["alive_end"] for r in ev.result("boids:3").random(suite)]
    b = [r["alive_end"] for r in ev.result("boids:4").random(suite)]
    assert p["alive_end"]["mean"] == pytest.approx(np.mean(np.subtract(a, b)))
    assert ev.paired_vs_baseline("boids:4") is None
    table = ev.table()
    assert "boids:3" in table and "paired vs boids:4" in table and "random-3" in table


@pytest.mark.parametrize(
    "spec,needle",
    [
        ("boids:7", "'boids:7'"),
        ("boids", "'boids'"),
        ("weights:1,2", "'weights:1,2'"),
        ("weights:1,nan,1,1,1", "nan"),
        ("nope", "'nope'"),
    ],
)
def test_bad_policy_specs_name_the_value(spec, needle):
    with pytest.raises(ValueError, match=needle):
        parse_policy(spec)


def test_parse_policy_fixed_weights():
    p = parse_policy("weights:0.1,0.2,0.3,0.4,0.5")
    np.testing.assert_allclose(np.asarray(p.weights), [0.1, 0.2, 0.3, 0.4, 0.5], rtol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("option", [1, 2, 3, 4])
def test_leader_flies_every_shipped_path_to_its_end_in_every_field(option):
    # SPEC 3.7-3.8: members never end an episode; the shipped paths are clear of every reference field
    scenes, paths = [], []
    for m in jaxflock.sim.scene.PAPER_OBSTACLE_COUNTS:
        for name in SHIPPED:
            scenes.append(jaxflock.Scene.reference(m))
            paths.append(jaxflock.load_path(name))
    run = jaxflock.FlockEnv(scenes, paths).rollout(jaxflock.BoidsPolicy.option(option))
    for e, (row, path) in enumerate(zip(run.per_env(), paths)):
        assert row["steps"] == len(path), (e, row)
    assert bool(np.all(np.asarray(run.final_state.alive[:, 0])))
    assert int(np.asarray(run.final_state.removal_kind[:, 0]).max()) == 0
