"""The PettingZoo and Gymnasium adapters (jaxflock.interop): the libraries'
own API checkers, removals and episode ends at the step JAX makes them,
trajectories equal to jaxflock.sim.dynamics driven directly, the vector env's
dead slots and SAME_STEP autoreset, and one-line errors for bad input."""

import subprocess
import sys

import jax
import numpy as np
import pytest

pytest.importorskip("pettingzoo")
pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from pettingzoo.test import parallel_api_test, parallel_seed_test  # noqa: E402

import jaxflock  # noqa: E402
from jaxflock.interop import FlockCentralEnv, FlockParallelEnv, FlockVectorEnv  # noqa: E402
from jaxflock.sim import dynamics  # noqa: E402
from jaxflock.sim.paths import LeaderPath  # noqa: E402
from jaxflock.sim.scene import Scene  # noqa: E402
from jaxflock.task import approaches

SMALL = Scene.reference(250, n_drones=6)
# members 1 and 2 are 0.5 apart on a line (x); flown at each other at 0.1/step they touch at step 2
COLLIDE = [[0, 0, 0], [-0.25, -3, 0], [0.25, -3, 0], [0, 3, 0], [0, 5, 0], [0, -6, 0]]
SAFE = [[0, 0, 0], [0, -3, 0], [0, -5, 0], [0, 3, 0], [0, 5, 0], [0, -7, 0]]
AT_EACH_OTHER = np.array([[1, 0, 0], [1, 0, 0], [-1, 0, 0], [1, 0, 0], [1, 0, 0], [1, 0, 0]], np.float32)


def scene_of(starts, centres=np.zeros((0, 3)), radii=np.zeros(0)) -> Scene:
    return Scene(np.asarray(starts, float), centres, radii)


def leader_blocked() -> Scene:
    """SAFE, with an obstacle on the leader's path a few steps ahead."""
    ahead = LeaderPath.load("test").trajectory()[5]
    return scene_of(SAFE, ahead[None, :], np.array([0.15]))


@jax.jit
def oracle(params, state, action):
    """The independent path: vector1's steering and one dynamics step."""
    return dynamics.step(params, state, approaches.VECTOR1.steer(params, state, action))


observe = jax.jit(approaches.VECTOR1.observe)


def same_state(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def spec5(state, kinds):
    """SPEC 5 rewards [N] from the positions, in numpy."""
    pos = np.asarray(state.pos, np.float64)
    dist = np.linalg.norm(pos - pos[0], axis=1)
    kinds = np.asarray(kinds)
    return np.where(kinds == dynamics.DRONE, -1000.0, np.where(kinds != dynamics.NONE, -500.0, 20.0 - dist))


def actions_of(env, full):
    return {a: full[int(a.split("_")[1])] for a in env.agents}


def one_line_error(excinfo, *words):
    text = str(excinfo.value)
    assert "\n" not in text, text
    for w in words:
        assert w in text, text
    # raised by the adapter's own checks, not from deep inside jax
    assert "interop" in str(excinfo.traceback[-1].path), excinfo.traceback[-1].path


# ------------------------------------------------------------ packaging
def test_importing_interop_imports_no_optional_package():
    code = (
        "import sys, jaxflock.interop; print([m for m in ('pettingzoo', 'gymnasium', 'jaxmarl') if m in sys.modules])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "[]"


def test_a_missing_optional_package_is_one_import_error_line(monkeypatch):
    import jaxflock.interop as interop

    monkeypatch.setitem(sys.modules, "pettingzoo", None)  # import pettingzoo now fails
    monkeypatch.delitem(sys.modules, "jaxflock.interop.pettingzoo_env")
    monkeypatch.delattr(interop, "FlockParallelEnv")
    with pytest.raises(ImportError) as excinfo:
        interop.FlockParallelEnv
    assert str(excinfo.value) == (
        "jaxflock.interop.FlockParallelEnv needs the optional package 'pettingzoo': pip install -e \".[marl]\""
    )
    with pytest.raises(AttributeError):
        interop.NoSuchEnv


# ------------------------------------------------------------ pettingzoo
@pytest.mark.parametrize("approach", ["vector1", "weights", "yawpitch"])
def test_parallel_api_test_passes(approach):
    env = FlockParallelEnv(approach, scene=SMALL, episode_length=30)
    assert env.possible_agents == [f"drone_{i}" for i in range(1, 6)]
    parallel_api_test(env, num_cycles=40)
    spec = approaches.get(approach)
    obs, _ = env.reset(seed=1)
    for agent in env.agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert obs[agent].dtype == np.float32 and obs[agent].shape == (spec.obs_size,)
        assert obs[agent] in env.observation_space(agent)
        box = env.action_space(agent)
        assert box.dtype == np.float32 and box.shape == (spec.action_size,)
        assert box.low[0] == np.float32(spec.action_low) and box.high[0] == np.float32(spec.action_high)


def test_parallel_api_test_passes_under_the_papers_rules():
    env = FlockParallelEnv("vector1", scene=SMALL, episode_length=30, rules=jaxflock.Rules.paper())
    assert env.params.rules == jaxflock.Rules.paper()
    parallel_api_test(env, num_cycles=40)


def test_parallel_seed_test_passes_and_seeds_give_starts():
    parallel_seed_test(lambda: FlockParallelEnv(scene=SMALL, episode_length=25), num_cycles=25)
    env = FlockParallelEnv(scene=SMALL)
    first = env.reset(seed=7)[0]
    other = env.reset(seed=8)[0]
    again = env.reset(seed=7)[0]
    assert all(np.array_equal(first[a], again[a]) for a in first)
    assert not all(np.array_equal(first[a], other[a]) for a in first)
    fixed = FlockParallelEnv(scene=SMALL, random_starts=False)
    fixed.reset(seed=3)
    same_state(fixed.swarm, dynamics.reset(fixed.params))


def test_parallel_trajectory_equals_dynamics_bit_for_bit():
    env = FlockParallelEnv(scene=SMALL, episode_length=0)
    obs, _ = env.reset(seed=11)
    state, rng = env.swarm, np.random.default_rng(0)
    for _ in range(30):
        full = np.zeros((6, 3), np.float32)
        full[1:] = rng.uniform(-1, 1, (5, 3))
        live = [int(a.split("_")[1]) for a in env.agents]
        full[[i for i in range(6) if i not in live]] = 0.0
        obs, rew, term, trunc, info = env.step(actions_of(env, full))
        state, kinds = oracle(env.params, state, full)
        same_state(env.swarm, state)
        o = np.asarray(observe(env.params, state))
        for i in live:
            np.testing.assert_array_equal(obs[f"drone_{i}"], o[i])
            assert rew[f"drone_{i}"] == pytest.approx(spec5(state, kinds)[i], abs=1e-4)


def test_a_removed_member_terminates_at_the_step_jax_removes_it():
    env = FlockParallelEnv(scene=scene_of(COLLIDE), random_starts=False, episode_length=0)
    env.reset(seed=0)
    state = env.swarm
    for step in (1, 2, 3):
        before = list(env.agents)
        obs, rew, term, trunc, info = env.step(actions_of(env, AT_EACH_OTHER))
        state, kinds = oracle(env.params, state, AT_EACH_OTHER)
        same_state(env.swarm, state)
        removed = {f"drone_{i}" for i in np.flatnonzero(np.asarray(kinds))}
        assert set(rew) == set(before)
        assert {a for a in before if term[a]} == removed
        assert not any(trunc.values())
        assert env.agents == [a for a in before if a not in removed]
        if step == 2:  # JAX removes both at their touch, kind drone, reward -1000
            assert removed == {"drone_1", "drone_2"}
            assert np.asarray(state.removed_at)[1:3].tolist() == [1, 1]
            assert rew["drone_1"] == rew["drone_2"] == -1000.0
            assert info["drone_1"] == {"removal": "drone"}
            assert not obs["drone_1"].any()  # a removed drone's row is zero
        else:
            assert not removed


def test_obstacle_hits_leader_loss_and_truncations_through_set_state():
    env = FlockParallelEnv(scene=SMALL, random_starts=False, episode_length=0)
    env.reset(seed=0)
    p = env.params
    base = np.asarray(dynamics.reset(p).pos, np.float64)
    east = np.tile([1.0, 0.0, 0.0], (6, 1))
    # member 3 just short of obstacle 0, flying into it: removed at once, -500
    centre, radius = np.asarray(p.centres[0], np.float64), float(p.radii[0])
    pos = base.copy()
    pos[3] = centre - [radius + 0.15, 0, 0]
    env.set_state(dynamics.make_state(p, pos, east, np.ones(6, bool), 0.0, 0.0, 0))
    _, rew, term, trunc, info = env.step(actions_of(env, np.tile([1, 0, 0], (6, 1)).astype(np.float32)))
    assert [a for a in term if term[a]] == ["drone_3"] and rew["drone_3"] == -500.0
    assert info["drone_3"] == {"removal": "obstacle"} and "drone_3" not in env.agents
    # the leader dives into the floor: every agent is terminated
    low = base.copy()
    low[0, 2] = 0.12
    env.set_state(dynamics.make_state(p, low, east, np.ones(6, bool), 0.0, -0.5, 0))
    before = list(env.agents)
    _, _, term, trunc, _ = env.step(actions_of(env, np.tile([1, 0, 0], (6, 1)).astype(np.float32)))
    assert all(term[a] for a in before) and not any(trunc.values()) and env.agents == []
    # the path's last step: a truncation for all
    env.set_state(dynamics.make_state(p, base, east, np.ones(6, bool), 0.0, 0.0, int(p.path_len) - 1), steps=5)
    _, _, term, trunc, _ = env.step(actions_of(env, np.tile([1, 0, 0], (6, 1)).astype(np.float32)))
    assert not any(term.values()) and all(trunc.values()) and env.agents == []
    # SPEC 5: fewer than half the drones alive truncates (4 alive, 2 of them collide)
    pos = base.copy()
    pos[1], pos[2] = base[0] + [-0.15, -3, 0], base[0] + [0.15, -3, 0]
    alive = np.array([True, True, True, True, False, False])
    env.set_state(dynamics.make_state(p, pos, east, alive, 0.0, 0.0, 0))
    assert env.agents == ["drone_1", "drone_2", "drone_3"]
    _, _, term, trunc, _ = env.step(actions_of(env, AT_EACH_OTHER))
    assert term == {"drone_1": True, "drone_2": True, "drone_3": False}
    assert trunc == {"drone_1": False, "drone_2": False, "drone_3": True} and env.agents == []


def test_episode_length_truncates_and_render_gives_a_frame():
    env = FlockParallelEnv(scene=SMALL, episode_length=3, render_mode="rgb_array")
    env.reset(seed=2)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
    for k in range(3):
        _, _, term, trunc, _ = env.step({a: env.action_space(a).sample() for a in env.agents})
        assert all(trunc.values()) == (k == 2)
    assert env.agents == []
    assert FlockParallelEnv(scene=SMALL).render() is None  # no render_mode


# ------------------------------------------------------------- gymnasium
@pytest.mark.parametrize("render_mode", [None, "rgb_array"])
def test_check_env_passes_for_the_central_env(render_mode):
    env = FlockCentralEnv(scene=SMALL, episode_length=20, render_mode=render_mode)
    check_env(env, skip_render_check=render_mode is None)
    obs, _ = env.reset(seed=0)
    assert obs.dtype == np.float32 and obs.shape == (approaches.CENTRAL.obs_size,)
    state = env.swarm
    weights = np.full(5, 0.5, np.float32)
    obs, reward, terminated, truncated, info = env.step(weights)
    after, kinds = dynamics.step(env.params, state, approaches.CENTRAL.steer(env.params, state, weights[None, :]))
    assert reward == pytest.approx(spec5(after, kinds)[1:].mean(), abs=1e-4)
    assert not terminated and not truncated and 0 < info["alive_fraction"] <= 1


def test_vector_env_equals_dynamics_per_swarm_bit_for_bit():
    env = FlockVectorEnv(num_swarms=3, n_drones=6, seed=4, episode_length=0)
    assert (
        env.num_envs == 15
        and env.observation_space.shape == (15, approaches.VECTOR1.obs_size)
        and env.action_space.shape == (15, 3)
    )
    obs, info = env.reset(seed=9)
    params = [jax.tree_util.tree_map(lambda x, e=e: x[e], env.params) for e in range(3)]
    states = [jax.tree_util.tree_map(lambda x, e=e: x[e], env.states) for e in range(3)]
    rng = np.random.default_rng(1)
    for _ in range(8):
        a = rng.uniform(-1, 1, (15, 3)).astype(np.float32)
        obs, rew, term, trunc, info = env.step(a)
        for e in range(3):
            full = np.zeros((6, 3), np.float32)
            full[1:] = a[5 * e : 5 * e + 5]
            states[e], kinds = oracle(params[e], states[e], full)
            same_state(jax.tree_util.tree_map(lambda x, e=e: x[e], env.states), states[e])
            np.testing.assert_array_equal(obs[5 * e : 5 * e + 5], np.asarray(observe(params[e], states[e]))[1:])
            np.testing.assert_allclose(rew[5 * e : 5 * e + 5], spec5(states[e], kinds)[1:], atol=1e-4)
    assert env.drone_steps == 8 * 15


def test_vector_env_equals_parallel_envs_dead_slots_and_same_step_autoreset():
    scenes = [scene_of(COLLIDE), scene_of(SAFE), leader_blocked()]
    env = FlockVectorEnv(scenes=scenes, path="test", random_starts=False, episode_length=5)
    assert env.metadata["autoreset_mode"].value == "SameStep"
    pz = [FlockParallelEnv(scene=s, random_starts=False, episode_length=5) for s in scenes]
    obs, info = env.reset(seed=0)
    for e, p in enumerate(pz):
        o, _ = p.reset(seed=0)
        np.testing.assert_array_equal(obs[5 * e : 5 * e + 5], np.stack([o[a] for a in p.possible_agents]))
    a = np.tile(AT_EACH_OTHER[1:], (3, 1))
    dead = np.zeros(15, bool)
    ends = {e: [] for e in range(3)}
    for step in range(1, 8):
        obs, rew, term, trunc, info = env.step(a)
        for e, p in enumerate(pz):
            s = slice(5 * e, 5 * e + 5)
            before = list(p.agents)
            o, r, te, tr, _ = p.step(actions_of(p, AT_EACH_OTHER))
            ended, lost = not p.agents, not bool(p.swarm.alive[0])
            for j, agent in enumerate(p.possible_agents):
                k = 5 * e + j
                if agent in before:  # a live slot: what the ParallelEnv says
                    assert term[k] == te[agent] and trunc[k] == tr[agent]
                    assert rew[k] == pytest.approx(r[agent], abs=1e-4)
                    assert info["_final_obs"][k] == (te[agent] or tr[agent])
                    if te[agent] or tr[agent]:
                        np.testing.assert_array_equal(info["final_obs"][k], o[agent])
                    else:
                        assert info["final_obs"][k] is None
                        np.testing.assert_array_equal(obs[k], o[agent])
                    if te[agent] and not ended:  # removed, the swarm flies on: a dead slot from here
                        dead[k] = True
                        assert not info["alive"][k] and not obs[k].any()
                else:  # a dead slot: zero obs, reward 0, no end until its swarm's episode ends
                    assert dead[k] and rew[k] == 0.0
                    assert term[k] == (ended and lost) and trunc[k] == (ended and not lost)
                    if not ended:
                        assert not info["alive"][k] and not obs[k].any() and not info["_final_obs"][k]
            if ended:  # every slot reports the end; the obs is the next episode's first, as reset() gives
                ends[e].append((step, "terminated" if lost else "truncated"))
                assert (term[s] | trunc[s]).all() and info["_final_obs"][s].all() and info["alive"][s].all()
                o0, _ = p.reset()
                np.testing.assert_array_equal(obs[s], np.stack([o0[x] for x in p.possible_agents]))
                dead[s] = False
        if step == 2:  # swarm 0's members 1, 2 touch and are removed; the others fly on
            assert term[:2].all() and (rew[:2] == -1000.0).all() and not term[2:].any()
            assert info["removal_kind"][:2].tolist() == [dynamics.DRONE] * 2
    assert ends[0] == ends[1] == [(5, "truncated")]  # the time limit, dead slots included
    # swarm 2's leader hits the obstacle ahead: terminated for all, again after its restart
    assert ends[2] == [(3, "terminated"), (6, "terminated")]
    assert env.drone_steps == 7 * 15


def test_vector_env_reports_leader_loss_as_termination_of_the_whole_swarm():
    env = FlockVectorEnv(scenes=[leader_blocked(), scene_of(SAFE)], path="test", random_starts=False, episode_length=0)
    env.reset(seed=0)
    a = np.tile(AT_EACH_OTHER[1:], (2, 1))
    for step in range(1, 6):
        obs, rew, term, trunc, info = env.step(a)
        if term[:5].all():
            break
    else:
        pytest.fail("the leader never reached the obstacle")
    assert not trunc.any() and not term[5:].any() and info["_final_obs"][:5].all()
    assert info["alive"][:5].all() and int(np.asarray(env.states.t)[0]) == 0  # swarm 0 restarted


# ----------------------------------------------------------- bad input
def test_bad_input_gives_one_value_error_naming_it():
    env = FlockParallelEnv(scene=SMALL)
    with pytest.raises(ValueError) as e:
        env.step({})
    one_line_error(e, "reset()")
    env.reset(seed=0)
    good = {a: np.zeros(3, np.float32) for a in env.agents}
    cases = [
        (dict(good, drone_1=np.zeros(4)), ["drone_1", "shape (3,)", "(4,)"]),
        (dict(good, drone_9=np.zeros(3)), ["'drone_9'", "unknown agent"]),
        (dict(good, leader=np.zeros(3)), ["'leader'"]),
        (dict(good, drone_2=np.array([0.0, 2.0, 0.0])), ["drone_2", "2.0", "[-1, 1]"]),
        (dict(good, drone_3=np.array([np.nan, 0, 0])), ["drone_3", "nan", "finite"]),
        (dict(good, drone_4=np.array([0, -np.inf, 0])), ["drone_4", "inf"]),
        (dict(good, drone_5="abc"), ["drone_5", "numbers", "abc"]),
        ({a: v for a, v in good.items() if a != "drone_2"}, ["drone_2", "no action"]),
        ([np.zeros(3)] * 5, ["dict"]),
    ]
    for actions, words in cases:
        with pytest.raises(ValueError) as e:
            env.step(actions)
        one_line_error(e, *words)
    with pytest.raises(ValueError) as e:
        env.action_space("drone_0")
    one_line_error(e, "'drone_0'")
    weights = FlockParallelEnv("weights", scene=SMALL)
    weights.reset(seed=0)
    acts = {a: np.full(5, 0.5, np.float32) for a in weights.agents}
    acts["drone_1"] = np.array([0.5, 0.5, 0.0, 0.5, 0.5])  # below 1e-4
    with pytest.raises(ValueError) as e:
        weights.step(acts)
    one_line_error(e, "drone_1", "0.0", "[0.0001, 1]")
    acts["drone_1"] = weights.action_space("drone_1").low  # the box's own float32 bound is inside it
    weights.step(acts)

    vec = FlockVectorEnv(num_swarms=2, n_drones=6, episode_length=10)
    vec.reset(seed=0)
    bad = np.zeros((10, 3), np.float32)
    bad[7, 1] = np.nan
    for actions, words in [
        (np.zeros((9, 3)), ["actions", "(10, 3)", "(9, 3)"]),
        (bad, ["actions[7, 1]", "swarm 1, drone 3", "nan"]),
        (np.full((10, 3), 1.5), ["actions[0, 0]", "1.5", "[-1, 1]"]),
    ]:
        with pytest.raises(ValueError) as e:
            vec.step(actions)
        one_line_error(e, *words)
    central = FlockCentralEnv(scene=SMALL)
    central.reset(seed=0)
    for action, words in [(np.zeros(3), ["action", "(5,)"]), (np.zeros(5), ["action[0]", "0.0"])]:
        with pytest.raises(ValueError) as e:
            central.step(action)
        one_line_error(e, *words)
    for make, words in [
        (lambda: FlockParallelEnv("central", scene=SMALL), ["'central'", "per-drone"]),
        (lambda: FlockVectorEnv("central", num_swarms=1, n_drones=6), ["'central'", "per-drone"]),
        (lambda: FlockCentralEnv("vector1", scene=SMALL), ["'vector1'", "per-swarm"]),
        (lambda: FlockParallelEnv("no_such", scene=SMALL), ["'no_such'"]),
        (lambda: FlockParallelEnv(scene=SMALL, render_mode="human"), ["'human'"]),
        (lambda: FlockParallelEnv(scene=SMALL, episode_length=-1), ["episode_length"]),
        (lambda: FlockVectorEnv(scenes=[SMALL], path="test", num_swarms=2), ["num_swarms"]),
    ]:
        with pytest.raises(ValueError) as e:
            make()
        assert "\n" not in str(e.value) and all(w in str(e.value) for w in words), str(e.value)
