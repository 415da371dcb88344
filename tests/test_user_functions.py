"""A user's functions are checked where they enter, and training stops at the
first non-finite value (issue 34, classes 1 and 3): each case against what a
user would otherwise meet (a failure deep inside JAX or brax, or a run that
goes on with NaN)."""

import dataclasses
import os

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import user_approach

from jaxflock.learning import PPOConfig, train
from jaxflock.learning.loop import TrainingDiverged
from jaxflock.learning.networks import MLPNetworks, make_networks
from jaxflock.task import approaches

V2 = approaches.VECTOR2
TINY = dict(
    num_envs=4,
    batch_size=4,
    num_minibatches=2,
    unroll_length=5,
    episode_length=100,
    n_drones=6,
    policy_hidden_layer_sizes=(8, 8),
    value_hidden_layer_sizes=(8, 8),
)


def tiny(iterations=2, **kw):
    cfg = PPOConfig(**dict(TINY, **kw))
    return dataclasses.replace(cfg, num_timesteps=cfg.drone_steps_per_iteration * iterations)


mine = user_approach


# ----------------------------------------------------- class 3: NaN stops training
def nan_reward(before, after, kinds, params):
    return jnp.full(after.pos.shape[:1], jnp.nan)


def test_a_nan_reward_stops_training_at_its_first_iteration(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(TrainingDiverged, match=r"training stopped at iteration 1: its \w+ is not finite"):
        train(tiny(iterations=3, reward=nan_reward), str(out), quiet=True)
    # nothing was saved at or after the first iteration: no checkpoint holds NaN parameters
    saved = os.listdir(out / "checkpoints") if (out / "checkpoints").exists() else []
    assert not [name for name in saved if name.isdigit()]


def test_a_nan_observation_stops_training_too(tmp_path):
    def nan_observe(params, state):
        return V2.observe(params, state) * jnp.nan

    with pytest.raises(TrainingDiverged, match="training stopped at iteration 1"):
        train(tiny(iterations=2, approach=mine(observe=nan_observe)), str(tmp_path / "run"), quiet=True)


def test_the_check_lets_a_finite_run_through(tmp_path):
    summary = train(tiny(iterations=2), str(tmp_path / "ok"), quiet=True)
    assert summary["iterations"] == 2


def test_the_first_non_finite_iteration_of_a_chunk_is_named():
    from jaxflock.learning.loop import check_finite

    metrics = {"total_loss": np.array([1.0, 2.0, np.nan, np.inf]), "episodes": np.array([1, 2, 3, 4])}
    with pytest.raises(TrainingDiverged, match="iteration 13: its total_loss"):
        check_finite(metrics, None, 10, 4)  # iterations 11-14; the parameters are not read once a metric is bad


# --------------------------------------- class 1: wrong shapes, named where they enter
def wrong(**fn):
    return tiny(iterations=1, **fn)


def short_observe(params, state):
    return V2.observe(params, state)[:, :-1]


def flat_steer(params, state, action):
    return V2.steer(params, state, action)[:, :2]


def column_reward(before, after, kinds, params):
    return jnp.zeros(after.pos.shape[:1] + (1,))


def per_drone_truncation(params, state):
    return state.alive


@pytest.mark.parametrize(
    "settings, needle",
    [
        (
            dict(approach=mine(observe=short_observe)),
            f"approach 'mine': observe(params, state) must return shape (6, {V2.obs_size}), got (6, {V2.obs_size - 1})",
        ),
        (
            dict(approach=mine(steer=flat_steer)),
            "approach 'mine': steer(params, state, action) must return shape (6, 3), got (6, 2)",
        ),
        (
            dict(reward=column_reward),
            "reward 'column_reward' (before, after, kinds, params) must return shape (6,), got (6, 1)",
        ),
        (
            dict(truncation=per_drone_truncation),
            "truncation 'per_drone_truncation' (params, state) must return shape (), got (6,)",
        ),
    ],
    ids=["observe", "steer", "reward", "truncation"],
)
def test_a_function_of_the_wrong_shape_is_named_before_training(tmp_path, settings, needle):
    with pytest.raises(ValueError) as err:
        train(wrong(**settings), str(tmp_path / "run"), quiet=True)
    assert needle in str(err.value)
    assert "\n" not in str(err.value)


def test_a_function_that_fails_on_the_shapes_is_named():
    import jaxflock

    def broken(params, state):
        raise KeyError("nope")

    env = jaxflock.FlockEnv(jaxflock.Scene.reference(0, n_drones=5), "test")
    with pytest.raises(
        ValueError, match=r"approach 'mine': observe\(params, state\) failed on one swarm's shapes: KeyError"
    ):
        env.rollout(_fixed(mine(observe=broken)), steps=3)


def _fixed(approach):
    """A policy of ``approach`` that acts with zeros."""
    from flax import struct

    @struct.dataclass
    class Zero:
        approach: object = struct.field(pytree_node=False)

        def act(self, obs, key):
            return jnp.zeros(obs.shape[:1] + (self.approach.action_size,), obs.dtype)

    return Zero(approach)


def none_factory(observation_size, action_size, preprocess_observations_fn):
    return None


def wide_factory(observation_size, action_size, preprocess_observations_fn):
    return MLPNetworks((8,), (8,))(observation_size + 1, action_size, preprocess_observations_fn)


@pytest.mark.parametrize(
    "factory, needle",
    [
        (none_factory, "network factory 'none_factory' must return brax's PPONetworks"),
        (wide_factory, f"network factory 'wide_factory': its networks fail on observations [B, {V2.obs_size}]"),
    ],
)
def test_a_network_factory_that_returns_something_else_is_named(factory, needle):
    with pytest.raises(ValueError) as err:
        make_networks(V2, factory)
    assert needle in str(err.value)


# ------------------------- class 4: a shipped name does not stand in for another value
def test_a_shipped_name_on_another_value_is_refused_at_training():
    v1 = approaches.get("vector1")

    def reversed_steer(params, state, action):
        return -v1.steer(params, state, action)

    with pytest.raises(ValueError, match="approach 'vector1' is the name of a shipped approach and this value differs"):
        PPOConfig(approach=dataclasses.replace(v1, steer=reversed_steer))
    assert PPOConfig(approach=v1).approach is v1  # the registered value itself is its name
    assert (
        PPOConfig(approach=dataclasses.replace(v1, name="reversed", steer=reversed_steer)).approach.name == "reversed"
    )


# ------------------------------ class 2: SPEC 3.4 holds for every approach's steer
@pytest.mark.parametrize(
    "scale, moves",
    [(10.0, "normalised"), (jnp.nan, "keeps"), (0.0, "keeps"), (jnp.inf, "keeps")],
    ids=["ten-times", "nan", "zero", "inf"],
)
def test_a_steer_of_any_length_gives_unit_directions_and_never_nan(scale, moves):
    import jaxflock

    def scaled_steer(params, state, action):
        turned = jnp.roll(state.dir, 1, axis=-1)  # another direction than the drone's own
        return scale * turned

    env = jaxflock.FlockEnv(jaxflock.Scene.reference(0, n_drones=5), "test")
    start = env.reset()
    run = env.rollout(_fixed(mine(steer=scaled_steer)), steps=2, state=start, record_positions=True)
    end = run.final_state
    pos = np.concatenate([np.asarray(start.pos)[None], np.asarray(run.metrics["pos"])])  # [3, N, 3]
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(np.asarray(end.dir)))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(end.dir), axis=-1), 1.0, atol=1e-6)
    steps = np.linalg.norm(np.diff(pos[:, 1:], axis=0), axis=-1)  # every member moves `speed` a step
    np.testing.assert_allclose(steps, float(env.params.speed), rtol=1e-5)
    if moves == "keeps":  # below 1e-12 or not finite: d_i kept (SPEC 3.4), so straight ahead
        np.testing.assert_allclose(np.asarray(end.dir)[1:], np.asarray(start.dir)[1:], atol=1e-6)
    else:
        assert np.abs(np.asarray(end.dir)[1:] - np.asarray(start.dir)[1:]).max() > 0.1


def test_a_unit_steer_is_kept_bit_for_bit():
    from jaxflock.task.approaches import as_directions

    d = jnp.asarray(np.random.default_rng(0).normal(size=(50, 3)), jnp.float32)
    unit = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    np.testing.assert_array_equal(np.asarray(as_directions(unit, unit[::-1])), np.asarray(unit))
