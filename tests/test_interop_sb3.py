"""jaxflock.interop.sb3: Stable-Baselines3's VecEnv over FlockVectorEnv, and
SB3 policies converted to JAX, checked against torch's own forward pass.

SB3 (and torch) are not in the CI install: the whole file is skipped there
and runs in the benchmark lane (``pip install torch==2.13.0 -e ".[sb3,dev]"``).
"""

import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import gymnasium  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import A2C, PPO  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize  # noqa: E402

import jaxflock  # noqa: E402
from jaxflock.interop import FlockVectorEnv, sb3  # noqa: E402
from jaxflock.task import approaches  # noqa: E402

pytestmark = pytest.mark.slow

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: tiny: 2 swarms of 4 drones, 6 member slots
TINY = dict(num_swarms=2, n_drones=4, episode_length=20)
OBS = approaches.get("vector1").obs_size


def tiny_ppo(env, **policy_kwargs):
    return PPO(
        "MlpPolicy", env, n_steps=16, batch_size=32, n_epochs=2, seed=0, device="cpu", policy_kwargs=policy_kwargs
    )


@pytest.fixture(scope="module")
def normalised():
    """PPO trained 3 rollouts through VecNormalize(SB3VecEnv): SiLU, SB3's initialisation."""
    env = VecNormalize(sb3.vec_env("vector1", seed=0, **TINY), norm_reward=False)
    model = tiny_ppo(env, net_arch=dict(pi=[32, 32], vf=[32]), activation_fn=torch.nn.SiLU)
    model.learn(3 * 16 * env.num_envs)
    assert model.num_timesteps == 3 * 16 * env.num_envs
    return model, env


@pytest.fixture(scope="module")
def raw():
    """PPO trained 2 rollouts on raw observations: ReLU, no orthogonal init (means of order 1 and beyond)."""
    env = sb3.vec_env("vector1", seed=1, **TINY)
    model = tiny_ppo(env, net_arch=dict(pi=[24, 16], vf=[16]), activation_fn=torch.nn.ReLU, ortho_init=False)
    model.learn(2 * 16 * env.num_envs)
    return model, env


def observations(n, mean, std, seed=0):
    """[n, OBS] float32: half drawn around the statistics, half plain standard normal."""
    rng = np.random.default_rng(seed)
    around = mean + std * rng.standard_normal((n // 2, OBS))
    return np.concatenate([around, rng.standard_normal((n - n // 2, OBS))]).astype(np.float32)


def torch_actions(model, seen):
    """torch's own answer on the observations the network sees: (Gaussian mean, predict's clipped action)."""
    with torch.no_grad():
        dist = model.policy.get_distribution(torch.as_tensor(seen))
        mean = dist.distribution.mean.numpy()
    action, _ = model.predict(seen, deterministic=True)
    return mean, action


def test_importing_without_sb3_is_one_clear_error():
    for blocked in ("stable_baselines3", "torch"):
        code = f"import sys; sys.modules[{blocked!r}] = None\nimport jaxflock.interop.sb3"
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
        assert proc.returncode != 0
        last = proc.stderr.strip().splitlines()[-1]
        assert last.startswith("ImportError:") and 'pip install -e ".[sb3]"' in last and repr(blocked) in last


def test_vecnormalized_policy_equals_torch(normalised):
    model, env = normalised
    policy = sb3.from_sb3(model, env)
    assert policy.approach.name == "vector1"
    obs = np.concatenate(
        [env.get_original_obs(), observations(250, env.obs_rms.mean, np.sqrt(env.obs_rms.var))]
    ).astype(np.float32)
    mean, clipped = torch_actions(model, env.normalize_obs(obs).astype(np.float32))
    assert np.std(mean) > 1e-3  # a trained net, not a constant
    np.testing.assert_allclose(np.asarray(policy.mean(obs)), mean, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(policy.act(obs, None)), clipped, atol=1e-5, rtol=1e-5)
    assert sb3.max_abs_difference(model, policy, obs, env) < 1e-5
    # the statistics matter: the same net on raw observations is another policy
    assert sb3.max_abs_difference(model, policy, obs) > 1e-3


def test_raw_policy_equals_torch_and_clips_to_the_box(raw):
    model, env = raw
    policy = sb3.from_sb3(model)  # the approach from the model's SB3VecEnv
    obs = observations(256, 0.0, 10.0, seed=1)
    mean, clipped = torch_actions(model, obs)
    assert np.max(np.abs(mean)) > 1.0  # some actions outside [-1, 1]: the clip is exercised
    np.testing.assert_allclose(np.asarray(policy.mean(obs)), mean, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(policy.act(obs, None)), clipped, atol=1e-5, rtol=1e-5)
    assert np.all(np.abs(np.asarray(policy.act(obs, None))) <= 1.0)
    assert sb3.max_abs_difference(model, policy, obs) < 1e-5
    run = jaxflock.FlockEnv(jaxflock.Scene.reference(750, n_drones=4), "test").rollout(policy, steps=5)
    assert np.all(np.isfinite(run.metrics["leader_distance"]))


def test_converted_policy_flies_in_flockenv_and_evaluate(normalised):
    model, env = normalised
    policy = sb3.from_sb3(model, env)
    scene = jaxflock.Scene.reference(750, n_drones=4)
    run = jaxflock.FlockEnv(scene, "test").rollout(policy, steps=40)
    m = run.metrics
    assert m["leader_distance"].shape == (40,) and m["alive"].shape == (40,)
    assert all(np.all(np.isfinite(np.asarray(v, np.float64))) for v in m.values())
    # batched: the policy is a pytree, jitted and vmapped over swarms with the environment
    batch = jaxflock.FlockEnv([scene, jaxflock.Scene.random(jax.random.PRNGKey(3), n_drones=4)], "test")
    assert batch.rollout(policy, steps=10).metrics["alive"].shape == (10, 2)
    ev = jaxflock.evaluate([("sb3", policy)], jaxflock.Suite.named("validation", scenes=2, n_drones=4), steps=20)
    rows = ev.results[0].per_scene
    assert len(rows) == 2 and all(np.isfinite(r["mean_leader_distance"]) for r in rows)
    a = jax.jit(policy.act)(jnp.zeros((4, OBS)), jax.random.PRNGKey(0))
    assert a.shape == (4, 3) and a.dtype == jnp.float32


def test_terminal_observation_is_the_last_obs_and_obs_the_reset_one():
    """At a time limit: the final observation equals a twin's (no time limit,
    the same actions) at that step, the returned one the episode's first
    (fixed starts), and SB3 is told it may bootstrap."""
    env = sb3.vec_env("vector1", seed=0, num_swarms=2, n_drones=4, episode_length=5, random_starts=False)
    twin = FlockVectorEnv("vector1", num_swarms=2, n_drones=4, episode_length=0, random_starts=False, seed=0)
    first = env.reset()
    np.testing.assert_array_equal(first, twin.reset(seed=0)[0])
    rng = np.random.default_rng(0)
    for t in range(1, 6):
        actions = rng.uniform(-1, 1, (env.num_envs, 3)).astype(np.float32)
        obs, rewards, dones, infos = env.step(actions)
        twin_obs = twin.step(actions)[0]
        assert obs.shape == (6, OBS) and rewards.dtype == np.float32 and dones.dtype == bool and len(infos) == 6
        if t < 5:
            assert not dones.any() and infos == [{}] * 6
            np.testing.assert_array_equal(obs, twin_obs)
    assert dones.all()
    assert all(i["TimeLimit.truncated"] is True for i in infos)
    np.testing.assert_array_equal(np.stack([i["terminal_observation"] for i in infos]), twin_obs)
    np.testing.assert_array_equal(obs, first)
    assert not np.array_equal(first, twin_obs)


def test_a_removed_member_is_terminated_not_truncated():
    """Members steered into the floor: the removed slot is done, not a time
    limit, its terminal observation the zero row of a removed drone, and the
    swarm's other slots fly on."""
    env = sb3.vec_env("vector1", seed=0, num_swarms=2, n_drones=4, episode_length=0, random_starts=False)
    env.reset()
    down = np.tile(np.float32([0, 0, -1]), (env.num_envs, 1))
    for _ in range(300):
        obs, rewards, dones, infos = env.step(down)
        if dones.any():
            break
    assert dones.any()
    for k in np.flatnonzero(dones):
        assert infos[k]["TimeLimit.truncated"] is False and rewards[k] == -500.0
        np.testing.assert_array_equal(infos[k]["terminal_observation"], np.zeros(OBS, np.float32))
        np.testing.assert_array_equal(obs[k], np.zeros(OBS, np.float32))  # a dead slot until its swarm resets
    assert all(infos[k] == {} for k in np.flatnonzero(~dones))


def test_seeding_and_the_vecenv_attributes():
    env = sb3.vec_env("vector1", seed=0, **TINY)
    assert env.seed(7) == [7] * 6
    a = env.reset()
    assert not np.array_equal(a, env.reset())  # no seed: the generator goes on
    env.seed(7)
    np.testing.assert_array_equal(a, env.reset())
    other = sb3.vec_env("vector1", seed=0, **TINY)
    other.seed(8)
    assert not np.array_equal(a, other.reset())
    with pytest.raises(ValueError, match="seed must be an integer"):
        env.seed(-1)
    assert env.get_attr("num_swarms") == [2] * 6 and env.get_attr("members", [0, 4]) == [3, 3]
    assert env.has_attr("drone_steps") and not env.has_attr("no_such_thing")
    assert env.env_is_wrapped(gymnasium.Wrapper) == [False] * 6
    with pytest.raises(NotImplementedError, match="call 'reset' on SB3VecEnv.vec"):
        env.env_method("reset")
    with pytest.raises(NotImplementedError, match="all of them"):
        env.set_attr("drone_steps", 0, indices=[1])
    env.set_attr("drone_steps", 5)
    assert env.vec.drone_steps == 5
    with pytest.raises(ValueError, match="env index 6 is not a slot"):
        env.get_attr("num_swarms", [6])
    with pytest.raises(NotImplementedError, match="no options"):
        env.set_options({"x": 1})
    with pytest.raises(ValueError, match="wraps a jaxflock FlockVectorEnv, got list"):
        sb3.SB3VecEnv([])


def one_line_error(match, call):
    with pytest.raises(ValueError, match=match) as err:
        call()
    assert "\n" not in str(err.value)


def test_bad_inputs_are_one_line_value_errors(normalised):
    model, env = normalised
    one_line_error("PPO or A2C model with MlpPolicy.*got dict", lambda: sb3.from_sb3({}))
    one_line_error("trained under VecNormalize: pass it", lambda: sb3.from_sb3(model))
    one_line_error("must be an SB3 VecNormalize.*got SB3VecEnv", lambda: sb3.from_sb3(model, env.venv))
    pendulum = VecNormalize(DummyVecEnv([lambda: gymnasium.make("Pendulum-v1")]))
    one_line_error(
        r"statistics have shape \(3,\), the model's observations \(67,\)", lambda: sb3.from_sb3(model, pendulum)
    )
    one_line_error(
        r"observations have shape \(67,\), approach 'weights' gives",
        lambda: sb3.from_sb3(model, env, approach="weights"),
    )
    small = sb3.vec_env("vector1", seed=0, **TINY)
    softsign = PPO("MlpPolicy", small, device="cpu", policy_kwargs=dict(activation_fn=torch.nn.Softsign))
    one_line_error("unsupported activation Softsign", lambda: sb3.from_sb3(softsign))
    sde = PPO("MlpPolicy", small, device="cpu", use_sde=True)
    one_line_error("Gaussian policy.*got StateDependentNoiseDistribution", lambda: sb3.from_sb3(sde))
    pend = PPO("MlpPolicy", DummyVecEnv([lambda: gymnasium.make("Pendulum-v1")]), device="cpu")
    one_line_error("give approach=", lambda: sb3.from_sb3(pend))
    # A2C's MlpPolicy is the same actor: it converts
    a2c = A2C("MlpPolicy", small, device="cpu", seed=0)
    assert sb3.max_abs_difference(a2c, sb3.from_sb3(a2c), observations(32, 0.0, 1.0)) < 1e-5
