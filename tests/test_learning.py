"""Learning: interfaces, rewards, masking, PPO, checkpoints, resume, brax adapter."""

import dataclasses
import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflock
from jaxflock import cli
from jaxflock.learning import checkpoint, rewards, training_env
from jaxflock.learning.networks import MLPNetworks
from jaxflock.learning.ppo import Batch, PPOConfig, build_env_params, make_train, policy_from_state
from jaxflock.learning.run import train
from jaxflock.learning.training_sets import TRAINING_SETS, build_slot_params, plan_slots
from jaxflock.sim import dynamics
from jaxflock.sim.paths import TRAIN_PATHS
from jaxflock.sim.scene import Scene
from jaxflock.task import approaches

pytestmark = pytest.mark.slow

TINY = dict(
    num_envs=8,
    batch_size=8,
    num_minibatches=2,
    unroll_length=10,
    episode_length=200,
    policy_hidden_layer_sizes=(16, 16),
    value_hidden_layer_sizes=(16, 16),
)


def tiny(approach="vector2", iterations=2, **kw):
    cfg = PPOConfig(approach=approach, **dict(TINY, **kw))
    return dataclasses.replace(cfg, num_timesteps=cfg.drone_steps_per_iteration * iterations)


def run_pure(cfg):
    """The whole run as one jitted pure function of the seed's key."""
    return jax.jit(make_train(cfg).train)(jax.random.PRNGKey(cfg.seed), build_env_params(cfg))


def init_pure(cfg):
    return jax.jit(make_train(cfg).init)(jax.random.PRNGKey(cfg.seed), build_env_params(cfg))


def leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ------------------------------------------------------------------ interfaces
def test_observation_sizes_follow_spec_table():
    sizes = {name: approaches.get(name).obs_size for name in ("weights", "vector1", "vector2")}
    # SPEC 5: 16 and 13; movement vector I lists 1+3+3 + 10*4 + 5*4 = 67 values (SPEC says 64, see README)
    assert sizes == {"weights": 16, "vector1": 67, "vector2": 13}
    assert approaches.get("weights").action_size == 5 and approaches.get("vector2").action_size == 3
    assert approaches.get("yawpitch").action_size == 2


def test_documented_layout_table_is_generated_from_the_code():
    doc = open(os.path.join(os.path.dirname(__file__), "..", "docs", "observations.md")).read()
    assert approaches.observation_tables() in doc


def test_training_sets_cover_counts_and_paths_evenly():
    plan = plan_slots("small", 18, seed=3)
    pairs = list(zip(plan.obstacles, plan.paths))
    assert sorted(set(pairs)) == sorted((m, p) for m in TRAINING_SETS["small"] for p in TRAIN_PATHS)
    assert all(pairs.count(p) == 2 for p in set(pairs))
    assert plan_slots("small", 18, seed=3) == plan
    with pytest.raises(ValueError, match="unknown training set 'huge'"):
        plan_slots("huge", 4, 0)


def test_random_fields_are_cleared_around_each_slots_path():
    plan = plan_slots("big", 3, seed=1, random_fields=True)
    params = build_slot_params(plan)
    for e, name in enumerate(plan.paths):
        traj = jaxflock.load_path(name).trajectory()
        m = int(params.n_obstacles[e])
        c = np.asarray(params.centres[e, :m], float)
        r = np.asarray(params.radii[e, :m], float)
        from scipy.spatial import cKDTree

        d, _ = cKDTree(traj).query(c)
        assert (d - r).min() >= 2.0 and m > 0.8 * plan.obstacles[e]


# ----------------------------------------------------------- rewards and ends
def _params(n=4, obstacles=0, codes=(0,) * 50):
    scene = Scene.reference(obstacles, n_drones=n)
    return jaxflock.build_params(scene, jaxflock.LeaderPath(list(codes), scene.starts[0]))


def test_rewards_by_hand():
    params = _params()
    pos = np.array([[0, 0, 10], [3, 4, 10], [50, 0, 0.15], [80, 0, 10.0]])
    dirs = np.array([[1, 0, 0], [1, 0, 0], [0, 0, -1], [1, 0, 0.0]])
    before = dynamics.make_state(params, pos, dirs, np.array([True, True, True, False]), 0.0, 0.0, 0)
    after, kinds = dynamics.step(params, before, before.dir)
    reward, valid = training_env.member_rewards(before, after, kinds)
    np.testing.assert_array_equal(np.asarray(valid), [False, True, True, False])
    assert float(reward[1]) == pytest.approx(20 - 5.0, abs=1e-5)  # 5 units behind, both moved +0.1 x
    assert float(reward[2]) == -500.0  # the floor
    assert float(reward[0]) == 0.0 and float(reward[3]) == 0.0  # leader, and a drone already removed


def test_the_comfort_shaping_by_hand():
    params = _params()
    pos = np.array([[0, 0, 10], [3, 4, 10], [10, 0, 10], [80, 0, 0.05]])
    before = dynamics.make_state(params, pos, np.tile([1.0, 0, 0], (4, 1)), np.ones(4, bool), 0.0, 0.0, 0)
    after, kinds = dynamics.step(params, before, before.dir)
    shaped = rewards.comfort_reward(k=2.0, radius=6.0)(before, after, kinds, params)
    assert float(shaped[1]) == pytest.approx(20 - 5.0, abs=1e-5)  # inside the radius: SPEC 5's
    assert float(shaped[2]) == pytest.approx(20 - 10 - 2 * (10 - 6), abs=1e-5)  # 4 units beyond, 2 each
    assert float(shaped[3]) == -500.0  # a removed member keeps SPEC 5's penalty, nothing more
    assert rewards.resolve("comfort").__name__ == "comfort_k0.5_r6"
    with pytest.raises(ValueError, match="k must be a number in"):
        rewards.comfort_reward(k=-1)


def test_truncation_rules():
    params = _params(n=6)
    cfg = training_env.RLConfig(approach="vector2", episode_length=100)
    pos = np.zeros((6, 3)) + [0, 0, 10]
    pos[1:, 0] = -60.0  # members 60 behind the leader
    s = dynamics.make_state(params, pos, np.tile([1.0, 0, 0], (6, 1)), np.ones(6, bool), 0.0, 0.0, 0)
    assert bool(training_env.truncation(s, jnp.int32(1), cfg))  # vector II: mean leader distance > 50
    assert not bool(training_env.truncation(s, jnp.int32(1), dataclasses.replace(cfg, approach="vector1")))
    assert bool(training_env.truncation(s, jnp.int32(100), dataclasses.replace(cfg, approach="vector1")))
    few = s.replace(alive=jnp.array([True, True, False, False, False, False]))
    assert bool(
        training_env.truncation(few, jnp.int32(1), dataclasses.replace(cfg, approach="vector1"))
    )  # 2 alive < 6/2


def test_auto_reset_and_random_starts():
    params = _params(obstacles=250, codes=(0,) * 3000)
    cfg = training_env.RLConfig(approach="vector2", episode_length=5, min_remaining=100)
    state = training_env.reset(params, jax.random.PRNGKey(0), cfg)
    assert 0 <= int(state.swarm.t) <= 2900
    start_t = int(state.start.t)
    for _ in range(5):
        state = training_env.step(params, state, jnp.tile(jnp.array([1.0, 0, 0]), (4, 1)), cfg)
    assert bool(state.done) and bool(state.truncated) and int(state.steps) == 0
    assert int(state.swarm.t) == start_t  # the prepared start took over
    np.testing.assert_array_equal(np.asarray(state.obs), np.asarray(state.start_obs))


# -------------------------------------------------------------------- masking
@pytest.fixture(scope="module")
def rollout_batch():
    cfg = tiny("vector2", iterations=1)
    trainer = make_train(cfg)
    params = build_env_params(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0), params)
    env_state, _, data = jax.jit(trainer.unroll)(
        state.params, state.normalizer, params, state.env_state, jax.random.PRNGKey(1)
    )
    obs, raw, log_prob, reward, valid, term, trunc, done = data
    sw = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  [T, E, ...] -> [E, T, ...]
    batch = Batch(
        obs=sw(obs),
        raw_action=sw(raw),
        log_prob=sw(log_prob),
        reward=sw(reward),
        valid=sw(valid),
        termination=sw(term),
        truncation=sw(trunc),
        next_obs=env_state.obs,
    )
    return trainer, state, batch


def test_transitions_after_removal_change_no_gradient(rollout_batch):
    trainer, state, batch = rollout_batch
    valid = np.asarray(batch.valid)
    assert (~valid[:, :, 1:]).any() and valid.any()  # some members were removed or invalid
    grad = jax.jit(jax.grad(lambda p, b: trainer.loss(p, state.normalizer, b, jax.random.PRNGKey(2))[0]))
    g0 = grad(state.params, batch)
    rng = np.random.default_rng(0)
    inval = ~valid

    def scramble(x, scale):
        x = np.asarray(x).copy()
        noise = rng.normal(scale=scale, size=x.shape).astype(x.dtype)
        mask = inval.reshape(inval.shape + (1,) * (x.ndim - inval.ndim))
        return jnp.asarray(np.where(mask, noise, x))

    garbage = batch.replace(
        obs=scramble(batch.obs, 100.0),
        raw_action=scramble(batch.raw_action, 5.0),
        log_prob=scramble(batch.log_prob, 50.0),
        reward=scramble(batch.reward, 1e3),
    )
    g1 = grad(state.params, garbage)
    for a, b in zip(jax.tree_util.tree_leaves(g0), jax.tree_util.tree_leaves(g1)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
    # and the observation statistics ignore them too
    from brax.training.acme import running_statistics

    n0 = running_statistics.update(state.normalizer, batch.obs, weights=batch.valid.astype(jnp.float32))
    n1 = running_statistics.update(state.normalizer, garbage.obs, weights=batch.valid.astype(jnp.float32))
    np.testing.assert_allclose(np.asarray(n0.mean), np.asarray(n1.mean), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(n0.std), np.asarray(n1.std), rtol=1e-6, atol=1e-6)


def test_masked_gradient_differs_when_valid_data_changes(rollout_batch):
    # the same check can fail: changing valid rows does change the gradient
    trainer, state, batch = rollout_batch
    grad = jax.jit(jax.grad(lambda p, b: trainer.loss(p, state.normalizer, b, jax.random.PRNGKey(2))[0]))
    g0 = grad(state.params, batch)
    g1 = grad(state.params, batch.replace(reward=batch.reward + 1.0 * batch.valid))
    diff = max(
        float(jnp.abs(a - b).max()) for a, b in zip(jax.tree_util.tree_leaves(g0), jax.tree_util.tree_leaves(g1))
    )
    assert diff > 1e-4


# ----------------------------------------------------------------------- PPO
def test_bad_configs_are_named():
    with pytest.raises(ValueError, match=r"batch_size \* num_minibatches \(6 \* 1 = 6\) must be divisible by num_envs"):
        PPOConfig(num_envs=4, batch_size=6, num_minibatches=1)
    with pytest.raises(ValueError, match="boids has fixed weights and nothing to learn"):
        PPOConfig(approach="boids")
    with pytest.raises(ValueError, match="unknown approach 'teleport'"):
        PPOConfig(approach="teleport")
    with pytest.raises(ValueError, match="unknown training set 'medium'"):
        PPOConfig(training_set="medium")
    with pytest.raises(ValueError, match="learning_rate"):
        PPOConfig(learning_rate=-1.0)
    with pytest.raises(ValueError, match="brax"):
        make_train(tiny("central"))


def test_same_seed_same_parameters_and_other_seed_differs():
    runs = []
    for seed in (0, 0, 1):
        runs.append(run_pure(tiny("weights", seed=seed))[0])
    leaves_equal(runs[0].params, runs[1].params)
    assert not np.array_equal(
        np.asarray(jax.tree_util.tree_leaves(runs[0].params)[0]),
        np.asarray(jax.tree_util.tree_leaves(runs[2].params)[0]),
    )


def test_reward_scaling_is_the_trainers_and_the_metric_is_in_the_tasks_units():
    # the first iteration's rollout comes before any update, so it is the same under any scaling;
    # the trainer scales what it learns from and reports the task's own (unscaled) mean reward
    out = {}
    for scaling in (0.01, 1.0):
        _, metrics = run_pure(tiny("vector2", iterations=1, reward_scaling=scaling))
        out[scaling] = float(np.asarray(metrics["mean_reward"])[0])
    assert abs(out[1.0]) > 1.0  # SPEC 5's per-step reward, of order 10
    np.testing.assert_allclose(out[0.01], out[1.0], rtol=1e-5)


def test_mean_reward_rises_on_a_tiny_configuration():
    # 16 envs, 60 iterations of ~37k member drone-steps: the decentralised weights
    # policy learns to follow the leader more closely; measured +2.1 to +3.0 over seeds 0-3
    cfg = PPOConfig(
        approach="weights",
        num_envs=16,
        batch_size=16,
        num_minibatches=4,
        unroll_length=20,
        episode_length=300,
        learning_rate=1e-3,
        policy_hidden_layer_sizes=(32, 32),
        value_hidden_layer_sizes=(32, 32),
        num_timesteps=37120 * 60,
        seed=0,
    )
    _, metrics = run_pure(cfg)
    rewards = np.asarray(metrics["mean_reward"])
    assert len(rewards) == 60
    first, last = np.mean(rewards[:10]), np.mean(rewards[-10:])
    assert last - first >= 1.0, (first, last)


# --------------------------------------------------------------- checkpoints
def test_checkpoint_round_trip_is_exact(tmp_path):
    cfg = tiny("vector1")
    state, _ = run_pure(cfg)
    from jaxflock.learning.run import config_json

    pol = policy_from_state(cfg, state)
    checkpoint.save(
        str(tmp_path), 2, config_json(cfg), pol.normalizer, pol.policy_params, train_state=jax.device_get(state)
    )
    restored = checkpoint.restore_train_state(str(tmp_path), init_pure(cfg))
    leaves_equal(jax.device_get(state), restored)
    loaded = checkpoint.load_policy(str(tmp_path))
    obs = jax.random.normal(jax.random.PRNGKey(0), (30, approaches.get("vector1").obs_size))
    np.testing.assert_array_equal(np.asarray(loaded.act(obs, None)), np.asarray(pol.act(obs, None)))


def test_resume_equals_uninterrupted_training(tmp_path):
    whole = tiny("vector2", iterations=4)
    half = dataclasses.replace(whole, num_timesteps=whole.drone_steps_per_iteration * 2)
    # uninterrupted, 2 iterations per host call; interrupted after 2 and resumed
    train(whole, str(tmp_path / "straight"), checkpoint_every=2, quiet=True)
    straight = checkpoint.restore_train_state(str(tmp_path / "straight"), init_pure(whole))
    run_dir = str(tmp_path / "run")
    train(half, run_dir, checkpoint_every=2, quiet=True)
    train(whole, run_dir, resume=True, checkpoint_every=2, quiet=True)
    resumed = checkpoint.restore_train_state(run_dir, init_pure(whole))
    assert int(resumed.iteration) == 4
    leaves_equal(straight.params, resumed.params)
    leaves_equal(straight.env_state, resumed.env_state)
    # and the host loop computes what the pure function of the key computes
    pure, _ = run_pure(whole)
    for a, b in zip(jax.tree_util.tree_leaves(pure.params), jax.tree_util.tree_leaves(resumed.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    rows = open(tmp_path / "run" / "metrics.csv").read().strip().splitlines()
    assert len(rows) == 1 + 4  # header + one row per iteration, across both runs
    with pytest.raises(ValueError, match="different configuration"):
        train(dataclasses.replace(whole, learning_rate=1e-2), run_dir, resume=True, quiet=True)


def test_trained_policy_runs_in_both_engines(tmp_path):
    from jaxflock.parity.compare import replay

    cfg = tiny("weights")
    train(cfg, str(tmp_path), quiet=True)
    policy = jaxflock.load_policy(str(tmp_path))
    scene = Scene.reference(250, n_drones=30)
    run = jaxflock.FlockEnv(scene, "test").rollout(policy, steps=100)
    assert run.per_env()[0]["steps"] == 100
    with jax.enable_x64(True):
        report = replay(scene, "test", jaxflock.load_policy(str(tmp_path)), steps=60)
    assert report.events_agree and report.max_position_error < 1e-9


def test_wrong_checkpoint_errors(tmp_path):
    cfg = tiny("vector2")
    train(cfg, str(tmp_path), quiet=True)
    with pytest.raises(ValueError, match="holds a 'vector2' policy, not 'vector1'"):
        checkpoint.load_policy(str(tmp_path), approach="vector1")
    cfg_dir = tmp_path / "checkpoints"
    step = max(int(d) for d in os.listdir(cfg_dir) if d.isdigit())
    target = cfg_dir / str(step) / "config" / "metadata"  # orbax's JsonSave file
    data = json.loads(target.read_text())
    data["obs_size"] = 12
    target.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="observation size 12"):
        checkpoint.load_policy(str(tmp_path))
    with pytest.raises(ValueError, match="no checkpoints"):
        checkpoint.load_policy(str(tmp_path / "nothing"))


def test_train_and_simulate_cli(tmp_path, capsys):
    out = tmp_path / "run"
    code = cli.main(
        [
            "train",
            "--approach",
            "yawpitch",
            "--set",
            "small",
            "--steps",
            "1e4",
            "--envs",
            "8",
            "--batch-size",
            "8",
            "--num-minibatches",
            "2",
            "--unroll-length",
            "10",
            "--episode-length",
            "200",
            "--hidden",
            "16,16",
            "--out",
            str(out),
            "--quiet",
        ]
    )
    assert code == 0, capsys.readouterr().err
    assert (out / "metrics.csv").exists() and (out / "learning_curve.png").exists()
    assert (out / "checkpoints").is_dir()
    code = cli.main(
        [
            "simulate",
            "--policy",
            str(out),
            "--obstacles",
            "0",
            "--steps",
            "50",
            "--quiet",
            "--no-plots",
            "--out",
            str(tmp_path / "sim"),
        ]
    )
    assert code == 0
    summary = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert summary["approach"] == "yawpitch" and summary["steps"] == 50
    assert cli.main(["simulate", "--policy", str(out), "--approach", "vector2", "--out", str(tmp_path)]) == 2
    assert "holds a 'yawpitch' policy" in capsys.readouterr().err
    assert (
        cli.main(
            [
                "train",
                "--approach",
                "vector2",
                "--set",
                "small",
                "--envs",
                "8",
                "--batch-size",
                "6",
                "--num-minibatches",
                "1",
                "--out",
                str(tmp_path / "bad"),
            ]
        )
        == 2
    )
    assert "must be divisible by num_envs" in capsys.readouterr().err
    assert cli.main(["train", "--approach", "teleport", "--out", str(tmp_path / "bad")]) == 2
    assert cli.main(["train", "--approach", "central", "--resume", "--out", str(out)]) == 2
    assert "not available for 'central'" in capsys.readouterr().err
    assert cli.main(["train", "--approach", "weights", "--set", "medium", "--out", str(tmp_path / "bad")]) == 2
    assert "unknown training set 'medium'" in capsys.readouterr().err


# ------------------------------------------------------------- brax adapter
def test_brax_adapter_runs_brax_ppo_train_unchanged(tmp_path):
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as brax_ppo

    import jaxflock.learning  # noqa: F401
    from jaxflock.learning.brax_central_env import CentralFlockEnv
    from jaxflock.learning.network_policy import NetworkPolicy

    env = CentralFlockEnv(build_slot_params(plan_slots("small", 3, 0)))
    assert env.observation_size == approaches.get("central").obs_size and env.action_size == 5
    make_policy, params, metrics = brax_ppo.train(
        env,
        num_timesteps=2000,
        episode_length=100,
        num_envs=8,
        batch_size=8,
        num_minibatches=2,
        unroll_length=5,
        num_updates_per_batch=1,
        num_evals=2,
        num_eval_envs=2,
        seed=0,
        normalize_observations=True,
        network_factory=functools.partial(
            ppo_networks.make_ppo_networks, policy_hidden_layer_sizes=(16, 16), value_hidden_layer_sizes=(16, 16)
        ),
    )
    assert "eval/episode_reward" in metrics and np.isfinite(float(metrics["eval/episode_reward"]))
    # brax's own make_ppo_networks: the tanh policy, which the NetworkPolicy must be told
    tanh = MLPNetworks((16, 16), (16, 16), parametrisation="tanh")
    policy = NetworkPolicy(params[0], params[1], approach="central", network=tanh)
    run = jaxflock.FlockEnv(Scene.reference(0), "test").rollout(policy, steps=40)
    assert run.per_env()[0]["steps"] == 40
    w = np.asarray(policy.act(jnp.zeros((1, env.observation_size)), None))
    assert w.shape == (1, 5) and w.min() >= 1e-4 and w.max() <= 1.0


def test_member_touching_the_leader_gets_minus_1000_and_the_episode_goes_on():
    # SPEC 3.8 / 5: the member that touches the leader is removed (-1000), the leader is not
    params = _params(n=4)
    cfg = training_env.RLConfig(approach="vector2", random_starts=False, episode_length=0)
    state = training_env.reset(params, jax.random.PRNGKey(0), cfg)
    pos = np.array([[0, 0, 10], [0.25, 0, 10], [0, 20, 10], [0, -20, 10.0]])
    dirs = np.array([[1, 0, 0], [-1, 0, 0], [1, 0, 0], [1, 0, 0.0]])
    swarm = dynamics.make_state(params, pos, dirs, np.ones(4, bool), 0.0, 0.0, 0)
    spec = approaches.get("vector2")
    state = state.replace(swarm=swarm, obs=spec.observe(params, swarm))
    new = training_env.step(params, state, jnp.asarray(dirs, jnp.float32), cfg)
    assert float(new.reward[1]) == -1000.0
    assert bool(new.member_done[1]) and not bool(new.member_done[2])
    assert not bool(new.done) and bool(new.swarm.alive[0]) and not bool(new.swarm.alive[1])
    assert float(new.reward[2]) == pytest.approx(20 - 20.0, abs=1e-4)


def test_seeds_side_by_side_equal_single_seed_runs(tmp_path, capsys):
    # four seeds in one vmapped program; seed k equals a run of seed k alone (3 iterations)
    cfg = tiny("weights", iterations=3)
    argv = [
        "train",
        "--approach",
        "weights",
        "--set",
        "small",
        "--envs",
        "8",
        "--batch-size",
        "8",
        "--num-minibatches",
        "2",
        "--unroll-length",
        "10",
        "--episode-length",
        "200",
        "--hidden",
        "16,16",
        "--steps",
        str(cfg.num_timesteps),
        "--checkpoint-every",
        "3",
        "--quiet",
    ]
    assert cli.main(argv + ["--seeds", "4", "--seed", "5", "--out", str(tmp_path / "many")]) == 0, (
        capsys.readouterr().err
    )
    header = open(tmp_path / "many" / "metrics.csv").readline().strip().split(",")
    assert {f"mean_reward_seed{s}" for s in (5, 6, 7, 8)} <= set(header)
    assert (tmp_path / "many" / "learning_curve.png").stat().st_size > 1000
    for seed in (5, 8):
        assert cli.main(argv + ["--seed", str(seed), "--out", str(tmp_path / f"one{seed}")]) == 0
        target = init_pure(dataclasses.replace(cfg, seed=seed))
        many = checkpoint.restore_train_state(str(tmp_path / "many" / f"seed_{seed}"), target)
        one = checkpoint.restore_train_state(str(tmp_path / f"one{seed}"), target)
        assert int(many.iteration) == int(one.iteration) == 3
        for a, b in zip(jax.tree_util.tree_leaves(many.params), jax.tree_util.tree_leaves(one.params)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
    loaded = checkpoint.load_policy(str(tmp_path / "many" / "seed_6"))
    assert loaded.approach.name == "weights"


def test_drone_minibatches_regroup_the_same_transitions(rollout_batch):
    """minibatch_unit="drone" only regroups rows: each drone's trajectory becomes a row
    of its own, so GAE (per drone trajectory) and the masked means over the whole
    batch are those of the swarm layout, to rounding."""
    from jaxflock.learning.ppo import drone_columns

    trainer, state, batch = rollout_batch
    columns = drone_columns(batch)
    b, t, n = batch.reward.shape
    assert columns.reward.shape == (b * n, t, 1) and columns.next_obs.shape == (b * n, 1, batch.obs.shape[-1])
    # row e * n + i of the columns is drone i of trajectory e, every step
    np.testing.assert_array_equal(np.asarray(columns.obs[3 * n + 2, :, 0]), np.asarray(batch.obs[3, :, 2]))
    loss = jax.jit(lambda bt: trainer.loss(state.params, state.normalizer, bt, jax.random.PRNGKey(2))[1])
    swarm, drone = loss(batch), loss(columns)
    for name in ("policy_loss", "value_loss", "valid_samples"):
        np.testing.assert_allclose(float(drone[name]), float(swarm[name]), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="minibatch_unit must be one of swarm, drone, got 'agent'"):
        PPOConfig(minibatch_unit="agent")


def test_rollout_advantages_are_gae_of_the_values_before_sgd(rollout_batch):
    """advantages="rollout" (SB3's, CleanRL's way): once per iteration, from the value
    network before SGD, targets by GAE and advantage = target - v (0 where truncated),
    each drone's trajectory on its own. The oracle is a plain loop over one trajectory."""
    trainer, state, batch = rollout_batch
    cfg = dataclasses.replace(trainer.cfg, advantages="rollout")
    rollout = make_train(cfg)
    filled = jax.jit(rollout.rollout_advantages)(state.params, state.normalizer, batch)
    values = np.asarray(
        rollout.networks.value_network.apply(state.normalizer, state.params.value, batch.obs), np.float64
    )
    boot = np.asarray(
        rollout.networks.value_network.apply(state.normalizer, state.params.value, batch.next_obs), np.float64
    )
    r, term, trunc = (np.asarray(x, np.float64) for x in (batch.reward, batch.termination, batch.truncation))
    g, lam = cfg.discounting, cfg.gae_lambda
    b, t_len, n = r.shape
    for e, i in [(0, 1), (1, 5), (b - 1, n - 1)]:
        acc, target = 0.0, np.zeros(t_len)
        for t in reversed(range(t_len)):
            nxt = boot[e, i] if t == t_len - 1 else values[e, t + 1, i]
            c, d = 1 - trunc[e, t, i], 1 - term[e, t, i]
            acc = c * (r[e, t, i] + g * d * nxt - values[e, t, i]) + g * lam * d * c * acc
            target[t] = acc + values[e, t, i]
        np.testing.assert_allclose(np.asarray(filled.target[e, :, i]), target, rtol=1e-4, atol=1e-4)
        expect = (target - values[e, :, i]) * (1 - trunc[e, :, i])
        np.testing.assert_allclose(np.asarray(filled.advantage[e, :, i]), expect, rtol=1e-4, atol=1e-4)
    # the loss takes them as given: zero advantages leave no policy gradient signal
    zeroed = filled.replace(advantage=jnp.zeros_like(filled.advantage))
    _, parts = jax.jit(lambda bt: rollout.loss(state.params, state.normalizer, bt, jax.random.PRNGKey(2)))(zeroed)
    assert float(parts["policy_loss"]) == 0.0


def test_a_rollout_advantage_run_trains_and_differs_from_brax_s_way():
    cfg = tiny("vector2", iterations=2, advantages="rollout")
    a, b = run_pure(cfg), run_pure(cfg)
    leaves_equal(a[0].params, b[0].params)  # deterministic
    brax_way = run_pure(dataclasses.replace(cfg, advantages="minibatch"))
    differ = [
        not np.array_equal(np.asarray(x), np.asarray(y))
        for x, y in zip(jax.tree_util.tree_leaves(a[0].params), jax.tree_util.tree_leaves(brax_way[0].params))
    ]
    assert any(differ)  # the switch is what ran


def test_dead_rows_kept_counts_a_removed_members_zero_rows():
    """dead_rows="kept" (SB3's way on a vector of member slots) records the same
    transitions as the default, but a removed member's later rows count: zero
    observation, reward 0, not ended until the swarm's episode terminates."""
    # statistics per iteration: the batch keeps raw observations (per step, the kept zero rows
    # enter the statistics, as in SB3, and every normalised row differs)
    masked_cfg = tiny("vector2", iterations=1, unroll_length=40, observation_statistics="iteration")
    kept_cfg = dataclasses.replace(masked_cfg, dead_rows="kept")
    runs = []
    for cfg in (masked_cfg, kept_cfg):
        trainer = make_train(cfg)
        params = build_env_params(cfg)
        state = jax.jit(trainer.init)(jax.random.PRNGKey(0), params)
        _, _, data = jax.jit(trainer.unroll)(
            state.params, state.normalizer, params, state.env_state, jax.random.PRNGKey(1)
        )
        runs.append([np.asarray(x) for x in data])
    (obs, raw, _, reward, valid, term, _, done), (obs_k, raw_k, _, reward_k, valid_k, term_k, _, _) = runs
    np.testing.assert_array_equal(obs, obs_k)  # the same flight
    np.testing.assert_array_equal(raw, raw_k)
    np.testing.assert_array_equal(reward, reward_k)
    members = np.arange(valid.shape[-1]) > 0
    assert np.all(valid_k == members) and not np.any(valid[..., 0])
    dead = members & ~valid  # rows of members removed before the step
    assert dead.sum() > 0  # removals happened in this unroll
    assert np.all(obs[dead] == 0) and np.all(reward[dead] == 0)
    np.testing.assert_array_equal(term_k[valid], term[valid])  # live rows end as before
    assert term[dead].all() and not term_k[dead & ~done[..., None]].any()  # dead rows go on until the episode ends
    with pytest.raises(ValueError, match="dead_rows must be one of masked, kept, got 'gone'"):
        PPOConfig(dead_rows="gone")
    assert "dead_rows" not in PPOConfig().to_json() and kept_cfg.to_json()["dead_rows"] == "kept"


def test_seeds_whose_slots_differ_in_shape_train_side_by_side(tmp_path):
    """Two environments per seed: seeds 0 and 1 draw different obstacle counts, so their
    parameters differ in shape; built together they share one padding (it used to fail
    with numpy's 'All input arrays must have the same shape')."""
    from jaxflock.learning.run import train
    from jaxflock.learning.training_sets import build_seed_params, plan_slots

    cfg = tiny("vector1", iterations=1, num_envs=2, batch_size=2, num_minibatches=1, n_drones=6)
    plans = [plan_slots(cfg.training_set, 2, s) for s in (0, 1)]
    assert max(plans[0].obstacles) != max(plans[1].obstacles)  # the case itself
    params = build_seed_params([cfg, dataclasses.replace(cfg, seed=1)])
    assert params.starts.shape == (2, 2, 6, 3)
    for s, plan in enumerate(plans):
        np.testing.assert_array_equal(np.asarray(params.n_obstacles[s]), plan.obstacles)
    train(cfg, str(tmp_path / "many"), quiet=True, seeds=2)
    for s in (0, 1):
        assert checkpoint.load_policy(str(tmp_path / "many" / f"seed_{s}")).approach.name == "vector1"


def _step_at(params, cfg, pos, dirs, t):
    state = training_env.reset(params, jax.random.PRNGKey(0), cfg)
    swarm = dynamics.make_state(params, pos, dirs, np.ones(len(pos), bool), 0.0, 0.0, t)
    state = state.replace(swarm=swarm, obs=cfg.approach.observe(params, swarm))
    return training_env.step(params, state, jnp.asarray(dirs, jnp.float32), cfg)


def test_the_paths_end_is_a_termination_or_a_bootstrapped_time_limit():
    """SPEC 5 ends an episode that uses up the path by termination; path_end="truncation"
    (the interop adapters' way) makes it a time limit, so the members' values are
    bootstrapped there; a leader's removal terminates either way."""
    params = _params(n=4)
    last = int(params.path_len) - 1
    pos = np.array([[0, 0, 10], [-3, 0, 10], [-6, 0, 10], [-9, 0, 10.0]])
    dirs = np.tile([1.0, 0, 0], (4, 1))
    spec5 = training_env.RLConfig(approach="vector2", random_starts=False, episode_length=0)
    limit = dataclasses.replace(spec5, path_end="truncation")
    ended, cut = _step_at(params, spec5, pos, dirs, last), _step_at(params, limit, pos, dirs, last)
    assert bool(ended.done) and not bool(ended.truncated)
    np.testing.assert_array_equal(np.asarray(ended.member_done), [False, True, True, True])
    assert bool(cut.done) and bool(cut.truncated)
    np.testing.assert_array_equal(np.asarray(cut.member_done), [False, False, False, False])
    np.testing.assert_array_equal(np.asarray(cut.reward), np.asarray(ended.reward))  # the same last step
    # one step before the end nothing ends in either
    assert not bool(_step_at(params, limit, pos, dirs, last - 1).done)
    # the leader, flying its path this low, touches the floor: a termination under both
    low = pos.copy()
    low[0] = [0, 0, 0.05]
    for cfg in (spec5, limit):
        lost = _step_at(params, cfg, low, dirs, 3)
        assert bool(lost.done) and not bool(lost.truncated) and bool(np.all(np.asarray(lost.member_done)[1:]))
    with pytest.raises(ValueError, match="path_end must be one of termination, truncation, got 'wall'"):
        PPOConfig(path_end="wall")
    with pytest.raises(ValueError, match="path_end='truncation' is for the per-drone trainer"):
        PPOConfig(approach="central", path_end="truncation")
    assert "path_end" not in PPOConfig().to_json()
    assert PPOConfig(path_end="truncation").to_json()["path_end"] == "truncation"


def _pooled(mean0, var0, count0, rows):
    """Mean and variance of a sample of ``count0`` values with ``mean0`` and ``var0``
    together with ``rows`` [k, d]: the exact pooled formulas, in float64."""
    count = count0 + len(rows)
    mean = (count0 * mean0 + rows.sum(0)) / count
    m2 = count0 * (var0 + (mean0 - mean) ** 2) + ((rows - mean) ** 2).sum(0)
    return mean, m2 / count


def test_per_step_statistics_normalise_each_step_by_the_statistics_so_far():
    """observation_statistics="step" (SB3's VecNormalize): before each step the
    statistics take in the live members' observations, and the batch keeps that
    step's normalised observation. The oracle replays the flight with the actions the
    unroll took, in plain training_env steps, and pools the statistics in numpy."""
    cfg = tiny("vector2", iterations=1, observation_statistics="step")
    trainer = make_train(cfg)
    params = build_env_params(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0), params)
    end, norm, data = jax.jit(trainer.unroll)(
        state.params, state.normalizer, params, state.env_state, jax.random.PRNGKey(1)
    )
    obs, raw = np.asarray(data[0], np.float64), data[1]
    step = jax.jit(jax.vmap(functools.partial(training_env.step, cfg=cfg.task)))
    n0 = state.normalizer
    mean, var, count = np.asarray(n0.mean, np.float64), np.asarray(n0.std, np.float64) ** 2, int(n0.count)
    env = state.env_state
    for t in range(cfg.unroll_length):
        rows = np.asarray(env.obs, np.float64)
        alive = np.asarray(env.swarm.alive) & (np.arange(rows.shape[1]) > 0)
        mean, var = _pooled(mean, var, count, rows[alive])
        count += alive.sum()
        expected = (rows - mean) / np.clip(np.sqrt(var), 1e-6, 1e6)
        np.testing.assert_allclose(obs[t], expected, rtol=1e-4, atol=2e-4)
        # the policy's own postprocessing (identity for the Gaussian, tanh for brax's); vector2's box is [-1, 1]
        env = step(params, env, trainer.networks.parametric_action_distribution.postprocess(raw[t]))
    assert int(norm.count) == count
    np.testing.assert_allclose(np.asarray(norm.mean), mean, rtol=1e-4, atol=1e-4)
    # the replay is the same flight, to rounding: another program, whose sums XLA may order another
    # way on some CPUs (measured on an AVX2 CPU: 1.2e-7 after these 10 steps; bit for bit with AVX-512)
    np.testing.assert_allclose(np.asarray(end.obs), np.asarray(env.obs), rtol=0, atol=1e-5)
    # brax's way keeps the raw observations and leaves the statistics to the iteration
    brax_way = make_train(dataclasses.replace(cfg, observation_statistics="iteration"))
    _, same, raw_data = jax.jit(brax_way.unroll)(
        state.params, state.normalizer, params, state.env_state, jax.random.PRNGKey(1)
    )
    np.testing.assert_array_equal(np.asarray(raw_data[0][0]), np.asarray(state.env_state.obs))
    assert int(same.count) == int(n0.count)
    with pytest.raises(ValueError, match="observation_statistics must be one of iteration, step, got 'epoch'"):
        PPOConfig(observation_statistics="epoch")
