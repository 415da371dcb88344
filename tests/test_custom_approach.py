"""A user's own approach, reward and network factory, defined in this file only,
go through every part of jaxflock: training, saving and loading, evaluation
and the PyBullet replay (issue: values, not names)."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.training.agents.ppo import networks as ppo_networks

import jaxflock
from jaxflock.learning import rewards
from jaxflock.learning.config import PPOConfig
from jaxflock.learning.run import train
from jaxflock.parity.compare import replay_windows
from jaxflock.sim.perception import unit_or
from jaxflock.task import approaches

pytestmark = pytest.mark.slow
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NAME = "boids2_plus_residual_under_test"
BOIDS2 = jnp.asarray(jaxflock.BOIDS_OPTIONS[2])


def observe(params, state):
    """Leader distance and the five principle vectors (16 values), zero for the
    leader and removed drones."""
    off = state.pos[0] - state.pos
    dist = jnp.sqrt(jnp.sum(off * off, axis=1, keepdims=True))
    obs = jnp.concatenate([dist, state.principles.reshape(-1, 15)], axis=1)
    member = state.alive & (jnp.arange(state.pos.shape[0]) > 0)
    return jnp.where(member[:, None], obs, 0.0)


def steer(params, state, action):
    """Boids' option 2 direction plus a bounded learned residual."""
    boids = jnp.sum(BOIDS2[None, :, None] * state.principles, axis=1)
    return unit_or(state.dir + boids + 0.3 * jnp.clip(action, -1.0, 1.0), state.dir)


RESIDUAL = jaxflock.Approach(
    name=NAME,
    description="boids option 2 plus a learned residual in [-0.3, 0.3]",
    features=(
        approaches.Feature("leader_distance", 1, "|p_L - p_i|", "units"),
        approaches.Feature("principles", 15, "the five principle vectors", "as SPEC 3"),
    ),
    action_size=3,
    action_low=-1.0,
    action_high=1.0,
    observe=observe,
    steer=steer,
)


def close_and_alive(before, after, kinds, params):
    """SPEC 5's reward less 0.5 per unit of leader distance beyond 8."""
    dist = jnp.sqrt(jnp.sum((after.pos - after.pos[0]) ** 2, axis=-1))
    return rewards.spec5_reward(before, after, kinds, params) - 0.5 * jnp.maximum(dist - 8.0, 0.0)


def small_net(observation_size, action_size, preprocess_observations_fn):
    return ppo_networks.make_ppo_networks(
        observation_size,
        action_size,
        preprocess_observations_fn=preprocess_observations_fn,
        policy_hidden_layer_sizes=(32,),
        value_hidden_layer_sizes=(32,),
    )


def tiny_config(**changes):
    cfg = PPOConfig(
        approach=RESIDUAL,
        reward=close_and_alive,
        network_factory=small_net,
        n_drones=10,
        num_envs=4,
        batch_size=4,
        num_minibatches=2,
        unroll_length=10,
        episode_length=100,
        **changes,
    )
    return dataclasses.replace(cfg, num_timesteps=3 * cfg.drone_steps_per_iteration)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("custom") / "run")
    cfg = tiny_config()
    result = train(cfg, out, quiet=True, checkpoint_every=3)
    return cfg, out, result


def test_no_file_of_the_package_names_the_users_approach():
    for folder, _, files in os.walk(os.path.join(ROOT, "jaxflock")):
        for name in files:
            if name.endswith((".py", ".cc", ".h", ".json", ".toml")):
                with open(os.path.join(folder, name), errors="replace") as fh:
                    text = fh.read()
                assert NAME not in text and "close_and_alive" not in text and "small_net" not in text, name


def test_training_records_the_values_by_name(trained):
    cfg, out, result = trained
    assert result["iterations"] == 3
    import json

    with open(os.path.join(out, "config.json")) as fh:
        saved = json.load(fh)
    assert (saved["approach"], saved["reward"], saved["network"]) == (NAME, "close_and_alive", "small_net")
    assert (saved["obs_size"], saved["action_size"]) == (16, 3)


def test_the_learning_environment_pays_the_users_reward():
    """On a swarm whose members trail the leader by 12, the shaped reward is SPEC 5's
    less 0.5 * (12 - 8) per member (the environment's rewards are unscaled: the trainer
    applies reward_scaling)."""
    from jaxflock.learning import training_env
    from jaxflock.sim import dynamics
    from jaxflock.sim.params import build_params

    scene = jaxflock.Scene.reference(0, n_drones=4)
    params = build_params(scene, jaxflock.LeaderPath.load("test"))
    pos = np.array([[0.0, 0, 10], [-12, 0, 10], [-12, 3, 10], [-12, -3, 10]])
    swarm = dynamics.make_state(params, pos, np.tile([1.0, 0, 0], (4, 1)), np.ones(4, bool), 0.0, 0.0, 0)
    action = jnp.zeros((4, 3))
    got, moved = {}, {}
    for reward in (rewards.spec5_reward, close_and_alive):
        cfg = training_env.RLConfig(approach=RESIDUAL, reward=reward, random_starts=False)
        state = training_env.reset(params, jax.random.PRNGKey(0), cfg).replace(swarm=swarm)
        new = training_env.step(params, state, action, cfg)
        got[reward.__name__], moved[reward.__name__] = np.asarray(new.reward), np.asarray(new.swarm.pos)
    np.testing.assert_array_equal(moved["spec5_reward"], moved["close_and_alive"])  # the reward steers nothing
    after = np.linalg.norm(moved["spec5_reward"][1:] - moved["spec5_reward"][0], axis=1)
    assert np.all(after > 11.5)
    np.testing.assert_allclose(got["spec5_reward"][1:], 20 - after, rtol=1e-5)
    np.testing.assert_allclose(got["close_and_alive"][1:] - got["spec5_reward"][1:], -0.5 * (after - 8), rtol=1e-5)
    assert got["close_and_alive"][0] == got["spec5_reward"][0] == 0.0  # the leader's row is not valid


def test_the_policy_loads_with_its_values_and_refuses_a_mismatch(trained):
    _, out, _ = trained
    with pytest.raises(ValueError, match=f"approach '{NAME}', which is not registered"):
        jaxflock.load_policy(out, network_factory=small_net)
    with pytest.raises(ValueError, match="trained with network factory 'small_net'"):
        jaxflock.load_policy(out, approach=RESIDUAL)
    other = dataclasses.replace(RESIDUAL, features=RESIDUAL.features[:1])
    with pytest.raises(ValueError, match="observation size 16 .* now has 1 and 3"):
        jaxflock.load_policy(out, approach=other, network_factory=small_net)
    with pytest.raises(ValueError, match=f"holds a '{NAME}' policy, not 'vector1'"):
        jaxflock.load_policy(out, approach="vector1", network_factory=small_net)
    policy = jaxflock.load_policy(out, approach=RESIDUAL, network_factory=small_net)
    assert policy.approach is RESIDUAL


def test_the_trained_policy_evaluates_against_boids_paired(trained):
    _, out, _ = trained
    policy = jaxflock.load_policy(out, approach=RESIDUAL, network_factory=small_net)
    suite = jaxflock.Suite.named("validation", scenes=2, n_drones=10)
    ev = jaxflock.evaluate(
        [("boids:2", jaxflock.BoidsPolicy.option(2)), ("mine", policy)], suite, baseline="boids:2", steps=150
    )
    paired = ev.paired_vs_baseline("mine")
    assert paired["baseline"] == "boids:2" and len(ev.result("mine").per_scene) == 2
    assert all(np.isfinite(r["mean_leader_distance"]) for r in ev.result("mine").per_scene)
    # a zero residual is boids option 2 itself: the JAX environment steers with the user's steer
    zero = policy.replace(policy_params=jax.tree_util.tree_map(jnp.zeros_like, policy.policy_params))
    ev0 = jaxflock.evaluate([("boids:2", jaxflock.BoidsPolicy.option(2)), ("zero", zero)], suite, steps=150)
    for mine, theirs in zip(ev0.result("zero").per_scene, ev0.result("boids:2").per_scene):
        assert mine["alive_end"] == theirs["alive_end"]
        assert abs(mine["mean_leader_distance"] - theirs["mean_leader_distance"]) < 1e-3


def test_the_trained_policy_replays_in_pybullet_windows(trained):
    _, out, _ = trained
    policy = jaxflock.load_policy(out, approach=RESIDUAL, network_factory=small_net)
    scene = jaxflock.Scene.reference(750, n_drones=10)
    report = replay_windows(scene, "test", policy, window=50, steps=200, tolerance=1e-3)
    assert report.windows == 4 and int(sum(r["steps"] for r in report.rows)) == 200
    assert report.agree, report.to_json()["first_disagreeing_window"]


def test_in_float64_the_replay_of_a_users_approach_agrees_to_1e6(trained):
    """SPEC 6.2's float64 tolerance, as for the shipped approaches (the steering's
    result, a read-only view of a float64 JAX array, is copied before it is written)."""
    _, out, _ = trained
    policy = jaxflock.load_policy(out, approach=RESIDUAL, network_factory=small_net)
    with jax.enable_x64(True):
        scene = jaxflock.Scene.reference(750, n_drones=10)
        report = replay_windows(scene, "test", policy, window=50, steps=150)
    assert report.precision == "float64" and report.tolerance == 1e-6 and report.windows == 3
    assert report.agree, report.to_json()["first_disagreeing_window"]


def test_registering_gives_the_command_line_a_handle(trained):
    _, out, _ = trained
    assert NAME not in approaches.APPROACHES
    jaxflock.register_approach(RESIDUAL)
    try:
        assert approaches.get(NAME) is RESIDUAL
        policy = jaxflock.load_policy(out, network_factory=small_net)
        assert policy.approach is RESIDUAL
        with pytest.raises(ValueError, match="taken by another approach"):
            jaxflock.register_approach(dataclasses.replace(RESIDUAL, description="another"))
        with pytest.raises(ValueError, match="belongs to a shipped approach"):
            jaxflock.register_approach(dataclasses.replace(RESIDUAL, name="vector1"))
    finally:
        del approaches.APPROACHES[NAME]


def test_networks_are_cached_by_value_not_by_name():
    from jaxflock.learning.networks import MLPNetworks, make_networks

    a = make_networks(RESIDUAL, MLPNetworks((16, 16), (16, 16)))
    assert make_networks(RESIDUAL, MLPNetworks((16, 16), (16, 16))) is a
    # the same name with another observation size builds other networks
    wider = dataclasses.replace(RESIDUAL, features=RESIDUAL.features + (approaches.Feature("x", 2, "x", "1"),))
    b = make_networks(wider, MLPNetworks((16, 16), (16, 16)))
    params = b.policy_network.init(jax.random.PRNGKey(0))
    assert params["params"]["MLP_0"]["hidden_0"]["kernel"].shape[0] == 18  # the Gaussian policy's MLP
