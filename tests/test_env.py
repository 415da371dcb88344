"""The environment as a user calls it; batching against a loop; determinism."""

import jax
import numpy as np
import pytest

import jaxflock
from jaxflock.sim import dynamics
from jaxflock.sim.paths import LeaderPath
from jaxflock.sim.scene import Scene
from jaxflock.task.policies import member_directions

SHORT = 400


def test_quickstart_api():
    scene = jaxflock.Scene.reference(obstacles=750)
    env = jaxflock.FlockEnv(scene, path="test")
    state = env.reset()
    assert state.pos.shape == (30, 3) and bool(state.alive.all())
    np.testing.assert_allclose(np.asarray(state.dir), np.tile([1.0, 0, 0], (30, 1)))
    np.testing.assert_allclose(np.asarray(state.pos), scene.starts.astype(np.float32))
    policy = jaxflock.BoidsPolicy.option(4)
    state, kinds = env.step(state, policy)
    assert int(state.t) == 1 and kinds.shape == (30,)
    run = env.rollout(policy, steps=SHORT)
    e = run.per_env()[0]
    assert set(e) >= {"steps", "alive_end", "update_ms", "mean_leader_distance", "collisions"}
    assert e["steps"] == SHORT and 1 <= e["alive_end"] <= 30  # the leader flies on (SPEC 3.8)
    assert e["update_ms"] > 0
    # alive at the end equals the final state's count
    assert e["alive_end"] == int(np.sum(np.asarray(run.final_state.alive)))


def _three_random_scenes(path):
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    return [Scene.random(k, m, clear_path=path.trajectory()) for k, m in zip(keys, (0, 300, 900))]


def test_vmapped_steps_equal_a_loop_over_single_envs_bit_for_bit():
    path = LeaderPath.load("train_2")
    scenes = _three_random_scenes(path)
    policy = jaxflock.BoidsPolicy.option(1)
    batch = jaxflock.FlockEnv(scenes, path)
    one = jax.jit(lambda p, s: dynamics.step(p, s, member_directions(policy, p, s, None)))
    params = [jax.tree_util.tree_map(lambda x: x[e], batch.params) for e in range(3)]
    state = batch.reset()
    singles = [jax.jit(dynamics.reset)(p) for p in params]
    removed = 0
    for t in range(150):  # each single env carried on its own, never re-synced
        state, kinds = batch.step(state, policy)
        for e in range(3):
            singles[e], k = one(params[e], singles[e])
            np.testing.assert_array_equal(np.asarray(k), np.asarray(kinds[e]))
            np.testing.assert_array_equal(np.asarray(singles[e].pos), np.asarray(state.pos[e]))
            np.testing.assert_array_equal(np.asarray(singles[e].principles), np.asarray(state.principles[e]))
        removed += int(np.sum(np.asarray(kinds) > 0))
    assert removed > 0  # the comparison covered collisions too


def test_single_envs_built_alone_match_the_batch_to_float_rounding():
    path = LeaderPath.load("train_2")
    scenes = _three_random_scenes(path)
    policy = jaxflock.BoidsPolicy.option(1)
    batch = jaxflock.FlockEnv(scenes, path)
    singles = [jaxflock.FlockEnv(s, path) for s in scenes]  # own padding and grid capacity
    state = batch.reset()
    for e, env in enumerate(singles):
        np.testing.assert_array_equal(np.asarray(state.pos[e]), np.asarray(env.reset().pos))
    for t in range(100):
        new, kinds = batch.step(state, policy)
        if t % 20 == 0:  # from the same snapshot, each env stepped alone gives the same step
            for e, env in enumerate(singles):
                mine = jax.tree_util.tree_map(lambda x: x[e], state)
                alone, alone_kinds = env.step(mine, policy)
                np.testing.assert_array_equal(np.asarray(alone_kinds), np.asarray(kinds[e]))
                # other shapes compile to other programs: equal up to a few float32 ulps
                np.testing.assert_allclose(np.asarray(alone.pos), np.asarray(new.pos[e]), rtol=1e-6, atol=1e-5)
                np.testing.assert_allclose(
                    np.asarray(alone.principles), np.asarray(new.principles[e]), rtol=1e-5, atol=1e-5
                )
        state = new


def test_same_seed_same_result_bit_for_bit():
    scene = Scene.random(jax.random.PRNGKey(9), 500)
    runs = [jaxflock.FlockEnv(scene, "train_1").rollout(jaxflock.BoidsPolicy.option(3), steps=SHORT) for _ in range(2)]
    for name, value in runs[0].metrics.items():
        np.testing.assert_array_equal(value, runs[1].metrics[name])
    np.testing.assert_array_equal(np.asarray(runs[0].final_state.pos), np.asarray(runs[1].final_state.pos))


def test_chunking_changes_the_result_only_by_float_rounding():
    # each chunk length is its own compiled program; over a short horizon the
    # swarm must agree to rounding (over long ones a chaotic swarm may diverge)
    env = jaxflock.FlockEnv(Scene.reference(250), "train_3")
    policy = jaxflock.BoidsPolicy.option(2)
    a = env.rollout(policy, steps=60, chunk=60)
    b = env.rollout(policy, steps=60, chunk=7)
    np.testing.assert_allclose(np.asarray(a.final_state.pos), np.asarray(b.final_state.pos), atol=1e-4)
    np.testing.assert_array_equal(a.metrics["alive"], b.metrics["alive"])
    c = env.rollout(policy, steps=60, chunk=7)
    np.testing.assert_array_equal(np.asarray(b.final_state.pos), np.asarray(c.final_state.pos))


def test_start_part_way_along_the_path():
    env = jaxflock.FlockEnv(Scene.reference(0), "test")
    path = LeaderPath.load("test")
    state = env.reset(start_step=3000)
    np.testing.assert_allclose(np.asarray(state.pos[0]), path.trajectory()[3000], atol=1e-3)
    offsets = np.asarray(state.pos - state.pos[0])
    np.testing.assert_allclose(offsets, Scene.reference(0).starts - Scene.reference(0).starts[0], atol=1e-3)
    run = env.rollout(jaxflock.BoidsPolicy.option(4), state=state)
    assert run.per_env()[0]["steps"] == len(path) - 3000  # to the path's end


def test_batched_reset_and_step_shapes():
    env = jaxflock.FlockEnv([Scene.reference(0)] * 4, "test")
    s = env.reset()
    assert s.pos.shape == (4, 30, 3)
    s, kinds = env.step(s, jaxflock.BoidsPolicy.option(1))
    assert kinds.shape == (4, 30) and np.all(np.asarray(s.t) == 1)


@pytest.mark.parametrize("kwargs,msg", [({"chunk": 0}, "chunk"), ({"steps": -3}, "steps"), ({"steps": 2.5}, "steps")])
def test_bad_rollout_arguments(kwargs, msg):
    env = jaxflock.FlockEnv(Scene.reference(0), "test")
    with pytest.raises(ValueError, match=msg):
        env.rollout(jaxflock.BoidsPolicy.option(1), **kwargs)


@pytest.mark.parametrize("bad", [[float("nan"), 1, 1, 1, 1], [-0.1, 1, 1, 1, 1], [1, 2, 3]])
def test_bad_weights(bad):
    with pytest.raises(ValueError, match="weight"):
        jaxflock.BoidsPolicy.custom(bad)


@pytest.mark.parametrize("bad", [0, 5, "4", True])
def test_unknown_option(bad):
    with pytest.raises(ValueError, match="unknown boids option"):
        jaxflock.BoidsPolicy.option(bad)


def test_shared_scene_copies_equal_separate_copies():
    scene = Scene.reference(500)
    policy = jaxflock.BoidsPolicy.option(4)
    shared = jaxflock.FlockEnv(scene, "test", num_envs=3)
    assert shared.params.centres.ndim == 2  # one copy of the field
    separate = jaxflock.FlockEnv([scene] * 3, "test")
    a = shared.rollout(policy, steps=200)
    b = separate.rollout(policy, steps=200)
    np.testing.assert_array_equal(np.asarray(a.final_state.pos), np.asarray(b.final_state.pos))
    assert a.metrics["alive"].shape == (200, 3)
