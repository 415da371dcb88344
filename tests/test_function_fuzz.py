"""Fuzzing a user's functions where they enter (issue 34): Hypothesis draws
outputs of wrong shapes, wrong dtypes and non-finite values for ``observe``,
``steer``, a reward, a truncation and a network factory, and each is met by
one ValueError that names the function, or (non-finite values, which no shape
check can see) by the documented outcome: SPEC 3.4 keeps a drone's direction
for a non-finite steer, and training stops at the first non-finite iteration
(``tests/test_user_functions.py``).

The oracle is what the function returns, not the code under test: a draw of
the right shape and a float dtype must pass, any other must be refused."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import user_approach
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxflock
from jaxflock.learning import rewards
from jaxflock.learning.networks import MLPNetworks, make_networks
from jaxflock.task import approaches, function_checks

V2 = approaches.VECTOR2
N = 5
ENV = jaxflock.FlockEnv(jaxflock.Scene.reference(0, n_drones=N), "test")
PARAMS, STATE = ENV.params, ENV.reset()
DTYPES = [jnp.float32, jnp.float16, jnp.int32, jnp.bool_, jnp.uint8, jnp.complex64]
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

shapes = st.lists(st.integers(0, 7), min_size=0, max_size=3).map(tuple)
dtypes = st.sampled_from(DTYPES)
fills = st.sampled_from([0.5, np.nan, np.inf, -np.inf])


def output(shape, dtype, fill):
    return lambda *args: jnp.full(shape, fill if jnp.issubdtype(dtype, jnp.floating) else 1, dtype)


def floating(dtype) -> bool:
    return bool(jnp.issubdtype(dtype, jnp.floating))


def refused_in_one_line(call, *words) -> str:
    with pytest.raises(ValueError) as err:
        call()
    text = str(err.value)
    assert "\n" not in text and all(w in text for w in words), text
    return text


@FUZZ
@given(shape=shapes, dtype=dtypes, fill=fills)
def test_observe_outputs(shape, dtype, fill):
    approach = user_approach(observe=output(shape, dtype, fill))
    call = lambda: function_checks.check_approach(approach, PARAMS, STATE)  # noqa: E731
    if shape == (N, V2.obs_size) and floating(dtype):
        call()  # shapes and dtype right: values are training's to check (it stops at NaN)
    else:
        refused_in_one_line(call, "approach 'mine': observe(params, state)")


@FUZZ
@given(shape=shapes, dtype=dtypes, fill=fills)
def test_steer_outputs(shape, dtype, fill):
    approach = user_approach(steer=output(shape, dtype, fill))
    call = lambda: function_checks.check_approach(approach, PARAMS, STATE)  # noqa: E731
    if shape == (N, 3) and floating(dtype):
        call()
    else:
        refused_in_one_line(call, "approach 'mine': steer(params, state, action)")


@FUZZ
@given(shape=shapes, dtype=dtypes, fill=fills)
def test_reward_outputs(shape, dtype, fill):
    reward = output(shape, dtype, fill)
    reward.__name__ = "drawn_reward"
    call = lambda: function_checks.check_reward(reward, rewards.spec5_truncation, PARAMS, STATE)  # noqa: E731
    if shape == (N,) and floating(dtype):
        call()
    else:
        refused_in_one_line(call, "reward 'drawn_reward'")


@FUZZ
@given(shape=shapes, dtype=dtypes)
def test_truncation_outputs(shape, dtype):
    truncation = output(shape, dtype, 0.5)
    truncation.__name__ = "drawn_truncation"
    call = lambda: function_checks.check_reward(rewards.spec5_reward, truncation, PARAMS, STATE)  # noqa: E731
    if shape == () and dtype == jnp.bool_:
        call()
    else:
        refused_in_one_line(call, "truncation 'drawn_truncation'")


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    extra_in=st.integers(-2, 2),
    extra_out=st.integers(-2, 2),
    value_extra=st.integers(0, 2),
    returns=st.sampled_from(["networks", "none", "tuple", "number"]),
)
def test_network_factories(extra_in, extra_out, value_extra, returns):
    """A factory building networks for other sizes, or returning something
    else, is named; one of the asked sizes passes."""
    import functools

    from brax.training.agents.ppo import networks as ppo_networks

    def drawn_factory(observation_size, action_size, preprocess_observations_fn):
        nets = MLPNetworks((8,), (8,))(
            max(1, observation_size + extra_in), max(1, action_size + extra_out), preprocess_observations_fn
        )
        if value_extra:
            value = ppo_networks.networks.make_value_network(
                max(1, observation_size + extra_in), preprocess_observations_fn, (8,)
            )
            nets = nets.replace(value_network=value) if hasattr(nets, "replace") else nets
        return {"networks": nets, "none": None, "tuple": (nets,), "number": 3}[returns]

    # a new value each draw: networks are cached by their factory
    factory = functools.partial(drawn_factory)
    factory.name = f"drawn_factory_{extra_in}_{extra_out}_{value_extra}_{returns}"
    right = returns == "networks" and max(1, V2.obs_size + extra_in) == V2.obs_size
    right = right and max(1, V2.action_size + extra_out) == V2.action_size
    if right:
        make_networks(V2, factory)
    else:
        refused_in_one_line(lambda: make_networks(V2, factory), "network factory")


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(fill=st.sampled_from([np.nan, np.inf, -np.inf, 1e30, 0.0]), rows=st.sets(st.integers(1, N - 1), min_size=1))
def test_non_finite_or_degenerate_steers_keep_the_direction(fill, rows):
    """No shape check sees values: SPEC 3.4 keeps d_i for a steer row that is
    not finite or shorter than 1e-12, normalises any other, and the state
    never holds NaN."""
    picked = jnp.zeros(N, bool).at[jnp.asarray(sorted(rows))].set(True)

    def drawn_steer(params, state, action):
        turned = jnp.roll(state.dir, 1, axis=-1)
        return jnp.where(picked[:, None], fill, turned)

    dirs = jaxflock.task.approaches.as_directions(drawn_steer(PARAMS, STATE, None), STATE.dir)
    new, _ = jax.jit(ENV.step_directions)(STATE, dirs)
    assert np.all(np.isfinite(np.asarray(new.pos))) and np.all(np.isfinite(np.asarray(new.dir)))
    kept = np.asarray(picked)
    got, before = np.asarray(dirs), np.asarray(STATE.dir)
    if np.isfinite(fill) and fill != 0.0:
        np.testing.assert_allclose(np.linalg.norm(got[kept], axis=-1), 1.0, rtol=1e-6)
    else:
        np.testing.assert_array_equal(got[kept], before[kept])
