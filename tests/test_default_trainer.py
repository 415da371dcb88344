"""The trainer's defaults since 2026-12-22 (issue 31): a Gaussian policy with a
learned log standard deviation (Stable-Baselines3's parametrisation) and
observation statistics learned every step; every earlier record still reads
as what it ran (brax's tanh policy, statistics once per iteration)."""

import dataclasses
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflock
from jaxflock import cli
from jaxflock.learning import PPOConfig, train
from jaxflock.learning.networks import MLPNetworks, make_networks
from jaxflock.learning.shipped import MODELS_DIR, shipped_models

TINY = dict(
    approach="vector2",
    num_envs=4,
    batch_size=4,
    num_minibatches=2,
    unroll_length=5,
    episode_length=100,
    n_drones=6,
    policy_hidden_layer_sizes=(16, 16),
    value_hidden_layer_sizes=(16, 16),
)


def test_the_default_is_the_gaussian_policy_with_step_statistics():
    cfg = PPOConfig()
    assert cfg.networks == MLPNetworks((64, 64), (64, 64), "silu", "gaussian")
    assert cfg.observation_statistics == "step"
    record = cfg.to_json()
    assert record["network"] == "mlp:silu:gaussian" and record["observation_statistics"] == "step"
    again = PPOConfig.from_json(record)
    assert again.networks == cfg.networks and again.observation_statistics == "step"


def test_the_centralised_approach_records_the_statistics_brax_computes():
    """brax's ppo.train updates its normaliser once per iteration: a central
    run's default is that, its record says so, and 'step' is refused there."""
    cfg = PPOConfig(approach="central")
    assert cfg.trainer == "brax" and cfg.observation_statistics == "iteration"
    assert "observation_statistics" not in cfg.to_json()  # no key: "iteration", as every record reads
    assert PPOConfig(approach="central", observation_statistics="iteration").observation_statistics == "iteration"
    with pytest.raises(ValueError, match="observation_statistics='step' is for the per-drone trainer"):
        PPOConfig(approach="central", observation_statistics="step")
    assert PPOConfig(approach="weights").observation_statistics == "step"


def test_the_gaussian_policy_is_sb3s_at_its_start():
    """SB3's ActorCriticPolicy at initialisation, by its definition: the action
    mean near 0 (orthogonal mean layer, gain 0.01), a log std of 0 per action
    (std 1), no tanh; hidden layers orthogonal with gain sqrt(2)."""
    nets = make_networks("vector1", MLPNetworks())
    params = nets.policy_network.init(jax.random.PRNGKey(0))
    layers = params["params"]
    np.testing.assert_array_equal(np.asarray(layers["std_logparam"]["log_value"]), np.zeros(3))
    w = np.asarray(layers["MLP_0"]["hidden_1"]["kernel"], np.float64)
    np.testing.assert_allclose(w.T @ w, 2.0 * np.eye(64), atol=1e-4)  # orthogonal, gain sqrt(2)
    mean_w = np.asarray(layers["Dense_0"]["kernel"], np.float64)
    np.testing.assert_allclose(np.linalg.svd(mean_w, compute_uv=False), 0.01, rtol=1e-4)
    from brax.training.acme import running_statistics, specs

    size = jaxflock.task.approaches.get("vector1").obs_size
    stats = running_statistics.init_state(specs.Array((size,), jnp.float32))
    obs = jax.random.normal(jax.random.PRNGKey(1), (1000, size))
    mean, std = nets.policy_network.apply(stats, params, obs)
    assert float(jnp.max(jnp.abs(mean))) < 0.5 and np.allclose(np.asarray(std), 1.0)
    # actions are not squashed: a sample lies outside [-1, 1] about a third of the time at std 1
    dist = nets.parametric_action_distribution
    raw = dist.sample_no_postprocessing((mean, std), jax.random.PRNGKey(2))
    outside = float(jnp.mean(jnp.abs(dist.postprocess(raw)) > 1.0))
    assert 0.25 < outside < 0.40, outside  # 2 * (1 - Phi(1)) = 0.317


OLD_RECORDS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "records", "shipped_2026-12-20.json")


def test_every_earlier_record_reads_as_what_it_ran():
    """The 16 models shipped until 2026-12-22 were trained before the change:
    their records hold no network and no statistics key, and read as brax's
    tanh policy with statistics per iteration; rebuilt, the record is unchanged."""
    with open(OLD_RECORDS) as fh:
        records = json.load(fh)["records"]
    assert len(records) == 16
    for name, rec in records.items():
        assert "network" not in rec and "observation_statistics" not in rec, name
        kept = {k: v for k, v in rec.items() if k not in ("trainer", "obs_size", "action_size", "rules")}
        cfg = PPOConfig.from_json(kept)
        assert cfg.networks.parametrisation == "tanh" and cfg.observation_statistics == "iteration", name
        back = cfg.to_json()
        assert "network" not in back and "observation_statistics" not in back, name


def test_every_shipped_model_comes_from_the_default_trainer():
    """Since 2026-12-22 every shipped model is trained by the defaults: the
    Gaussian policy, statistics every step where the trainer is ours (brax's
    ppo.train: once per iteration), under the amended rules; its policy
    reloads as the network its record names."""
    names = shipped_models(MODELS_DIR)
    assert len(names) >= 16
    for name in names:
        with open(f"{MODELS_DIR}/{name}/model.json") as fh:
            rec = json.load(fh)["config"]
        # the default's Gaussian; a recipe may set its starting std (hybrid_small: 0.03)
        assert rec.get("network", "").split(":std=")[0] == "mlp:silu:gaussian", name
        brax = rec["trainer"] == "brax"
        assert rec.get("observation_statistics", "iteration") == ("iteration" if brax else "step"), name
        assert "avoidance=drones" in rec["rules"], name
        policy = jaxflock.load_policy(name)
        assert policy.network.parametrisation == "gaussian", name


def test_a_default_run_trains_records_and_reloads(tmp_path):
    cfg = PPOConfig(**TINY)
    cfg = dataclasses.replace(cfg, num_timesteps=2 * cfg.drone_steps_per_iteration)
    train(cfg, str(tmp_path / "run"), quiet=True)
    with open(tmp_path / "run" / "config.json") as fh:
        rec = json.load(fh)
    assert rec["network"] == "mlp:silu:gaussian" and rec["observation_statistics"] == "step"
    policy = jaxflock.load_policy(str(tmp_path / "run"))
    assert policy.network == MLPNetworks((16, 16), (16, 16))
    # the policy's log std was learned: it moved from 0
    log_std = np.asarray(policy.policy_params["params"]["std_logparam"]["log_value"])
    assert np.all(np.isfinite(log_std)) and np.abs(log_std).max() > 0
    env = jaxflock.FlockEnv(jaxflock.Scene.reference(0, n_drones=6), "test")
    run = env.rollout(policy, steps=5)
    assert np.all(np.isfinite(np.asarray(run.final_state.pos)))


def _run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    _, err = capsys.readouterr()
    return code, err


@pytest.mark.parametrize(
    "flags, network, statistics",
    [
        ([], "mlp:silu:gaussian", "step"),
        (["--parametrisation", "tanh", "--observation-statistics", "iteration"], None, None),
    ],
    ids=["default", "before"],
)
def test_the_command_line_trains_either_and_records_it(tmp_path, capsys, flags, network, statistics):
    base = ["train", "--approach", "vector2", "--set", "small", "--envs", "4", "--batch-size", "4"]
    base += ["--num-minibatches", "2", "--unroll-length", "5", "--episode-length", "100", "--hidden", "16,16"]
    out = tmp_path / "run"
    code, err = _run(capsys, *base, *flags, "--steps", 2 * 5 * 4 * 29, "--quiet", "--out", out)
    assert code == 0, err
    with open(out / "config.json") as fh:
        rec = json.load(fh)
    # "before" records exactly as every earlier run did: neither key
    assert rec.get("network") == network and rec.get("observation_statistics") == statistics
    # a resume asking for the other kind is refused, naming the field
    other = ["--parametrisation", "tanh"] if not flags else []
    if other:
        code, err = _run(capsys, *base, *other, "--steps", 4 * 5 * 4 * 29, "--resume", "--quiet", "--out", out)
        assert code == 2 and "network was 'mlp:silu:gaussian', now 'mlp:silu'" in err, err


def test_one_iteration_under_either_parametrisation_moves_the_policy():
    """One iteration under each parametrisation: finite losses, and the
    policy moves (a learned log std that never moved, or NaN, would show)."""
    from jaxflock.learning.ppo import build_env_params, make_train

    for parametrisation in ("gaussian", "tanh"):
        cfg = PPOConfig(**TINY, network_factory=MLPNetworks((16, 16), (16, 16), parametrisation=parametrisation))
        trainer = make_train(dataclasses.replace(cfg, num_timesteps=cfg.drone_steps_per_iteration))
        params = build_env_params(cfg)
        state = jax.jit(trainer.init)(jax.random.PRNGKey(0), params)
        new, metrics = jax.jit(lambda s: trainer.iterations(s, params, 1))(state)
        assert all(math.isfinite(float(np.asarray(v).ravel()[-1])) for v in metrics.values()), parametrisation
        moved = max(
            float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
            for a, b in zip(
                jax.tree_util.tree_leaves(new.params.policy), jax.tree_util.tree_leaves(state.params.policy)
            )
        )
        assert moved > 1e-5, parametrisation


def test_the_initial_std_is_the_gaussians_start_and_its_record():
    """``initial_std``: the learned log std starts at its log (brax's LogParam),
    samples spread by it, the record names it and reads back; the default's
    record is unchanged, and a tanh policy or a bad value is refused in one line."""
    net = MLPNetworks(initial_std=0.25)
    nets = make_networks("vector1", net)
    params = nets.policy_network.init(jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(params["params"]["std_logparam"]["log_value"]), math.log(0.25) * np.ones(3))
    cfg = PPOConfig(approach="vector1", network_factory=net)
    assert cfg.to_json()["network"] == "mlp:silu:gaussian:std=0.25"
    assert PPOConfig.from_json(cfg.to_json()).networks == net
    assert PPOConfig().to_json()["network"] == "mlp:silu:gaussian"
    from brax.training.acme import running_statistics, specs

    stats = running_statistics.init_state(specs.Array((67,), jnp.float32))
    mean, std = nets.policy_network.apply(stats, params, jnp.zeros((4000, 67)))
    raw = nets.parametric_action_distribution.sample_no_postprocessing((mean, std), jax.random.PRNGKey(3))
    assert abs(float(jnp.std(raw)) - 0.25) < 0.01  # 12,000 draws: the std's error is about 0.0016
    for bad, words in [(0.0, "positive finite"), (float("inf"), "positive finite"), ("1", "positive finite")]:
        with pytest.raises(ValueError, match=words):
            MLPNetworks(initial_std=bad)
    with pytest.raises(ValueError, match="needs parametrisation='gaussian'"):
        MLPNetworks(parametrisation="tanh", initial_std=0.5)


def test_an_experiment_file_and_the_command_line_name_the_initial_std(tmp_path, capsys):
    from jaxflock.results.experiment import load_experiment

    recipe = tmp_path / "r.toml"
    recipe.write_text('[train]\napproach = "vector1"\nnetwork = "mlp:silu:gaussian:std=0.5"\n')
    assert load_experiment(str(recipe)).ppo.networks == MLPNetworks(initial_std=0.5)
    recipe.write_text('[train]\napproach = "vector1"\nnetwork = "mlp:silu:gaussian:std=big"\n')
    with pytest.raises(ValueError, match="network 'mlp:silu:gaussian:std=big' is not an MLP record"):
        load_experiment(str(recipe))
    base = ["train", "--approach", "vector2", "--set", "small", "--envs", "4", "--batch-size", "4"]
    base += ["--num-minibatches", "2", "--unroll-length", "5", "--episode-length", "100", "--hidden", "16,16"]
    out = tmp_path / "run"
    code, err = _run(capsys, *base, "--initial-std", "0.5", "--steps", 2 * 5 * 4 * 29, "--quiet", "--out", out)
    assert code == 0, err
    with open(out / "config.json") as fh:
        assert json.load(fh)["network"] == "mlp:silu:gaussian:std=0.5"
    assert jaxflock.load_policy(str(out)).network == MLPNetworks((16, 16), (16, 16), initial_std=0.5)
    for bad in ("-1", "nan", "0"):
        code, err = _run(capsys, *base, "--initial-std", bad, "--steps", 10, "--quiet", "--out", tmp_path / "bad")
        assert code == 2 and "--initial-std" in err and repr(bad) in err, err
