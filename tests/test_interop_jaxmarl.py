"""jaxflock's jaxmarl interface (jaxflock.interop.jaxmarl_env): a rollout
through it is FlockEnv's rollout bit for bit; spaces, rewards, dones and input
checks follow SPEC 5 and jaxmarl's conventions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import jaxflock
from jaxflock.sim import dynamics
from jaxflock.sim.paths import LeaderPath
from jaxflock.sim.scene import Scene, WorldConfig
from jaxflock.task import approaches

jaxmarl_env = pytest.importorskip("jaxflock.interop.jaxmarl_env")
FlockMultiAgentEnv = jaxmarl_env.FlockMultiAgentEnv
MultiAgentEnv = jaxmarl_env.MultiAgentEnv

STEPS = 300  # path length of the small scene


@struct.dataclass
class LinearPolicy:
    """Deterministic: a linear map of each observation row, squashed into the action box."""

    w: jax.Array
    approach: str = struct.field(pytree_node=False)

    def act(self, obs, key):
        spec = approaches.get(self.approach)
        u = jnp.tanh(obs @ self.w.astype(obs.dtype))
        return spec.action_low + (u + 1) * 0.5 * (spec.action_high - spec.action_low)


def linear_policy(name, seed=0):
    """Random weights plus a pull towards the leader, so members fly for a while before they crash."""
    spec = approaches.get(name)
    w = np.asarray(jax.random.normal(jax.random.PRNGKey(seed), (spec.obs_size, spec.action_size))) * 0.3
    s = spec.slices()
    lead = s.get("leader_unit", s.get("leader_following"))
    w[lead, :3] += 2.0 * np.eye(3)
    return LinearPolicy(jnp.asarray(w, jnp.float32), name)


@pytest.fixture(scope="module")
def small():
    """10 drones, a 300-step path and about 70 obstacles next to the start (compiles fast)."""
    world = WorldConfig(field_box=((5.0, 45.0), (-10.0, 25.0), (0.0, 20.0)))
    test = LeaderPath.load("test")
    path = LeaderPath(test.codes[:STEPS], test.start, name="short")
    scene = Scene.random(jax.random.PRNGKey(3), 80, n_drones=10, world=world, clear_path=path.trajectory(world))
    return scene, path


def marl_rollout(env, policy, keys, steps):
    """jit(vmap(reset + lax.scan of step_env)) through jaxmarl's dict interface.

    Returns per step [S, E, ...]: positions, alive, removed_at, the agents'
    dones [S, E, N - 1], ``__all__``, ``terminated`` and the start states."""
    spec = approaches.get(policy.approach)

    def one(key):
        obs, state = env.reset(key)

        def body(carry, k):
            state, obs = carry
            # each agent's action from its own observation row (row 0, the leader's, is zero as in FlockEnv)
            rows = jnp.stack([jnp.zeros(spec.obs_size, jnp.float32)] + [obs[a] for a in env.agents])
            act = policy.act(rows, None)
            actions = {a: act[i + 1] for i, a in enumerate(env.agents)}
            obs, state, rewards, dones, infos = env.step_env(k, state, actions)
            s = state.swarm
            agent_dones = jnp.stack([dones[a] for a in env.agents])
            return (state, obs), (s.pos, s.alive, s.removed_at, agent_dones, dones["__all__"], infos["terminated"])

        _, out = jax.lax.scan(body, (state, obs), jax.random.split(key, steps))
        return out, state

    return jax.jit(jax.vmap(one))(keys)


@pytest.mark.parametrize(
    "name, random_starts, n_envs, rules",
    [
        ("vector1", False, 2, "default"),
        ("vector2", True, 3, "default"),
        ("weights", False, 2, "contacts=boxes,removal=one-sided,update=sequential"),
    ],
    ids=["layout", "random-starts", "sequential-boxes"],
)
def test_vmapped_rollout_equals_flockenv_bit_for_bit(small, name, random_starts, n_envs, rules):
    scene, path = small
    policy = linear_policy(name)
    flock = jaxflock.FlockEnv(scene, path, num_envs=n_envs, rules=jaxflock.Rules.parse(rules))
    env = FlockMultiAgentEnv(
        flock.params, approach=name, random_starts=random_starts, episode_length=0, min_remaining=150
    )
    keys = jax.random.split(jax.random.PRNGKey(7), n_envs)
    _, starts = jax.jit(jax.vmap(env.reset))(keys)
    t0 = np.asarray(starts.swarm.t)
    steps = STEPS - int(t0.min())
    (pos, alive, removed_at, agent_dones, all_done, terminated), start = marl_rollout(env, policy, keys, steps)
    pos, alive, removed_at = (np.asarray(x).swapaxes(0, 1) for x in (pos, alive, removed_at))  # [S, E, ...]
    agent_dones, all_done, terminated = (np.asarray(x).swapaxes(0, 1) for x in (agent_dones, all_done, terminated))
    if random_starts:
        assert len(set(t0.tolist())) == n_envs and t0.max() <= STEPS - 150  # distinct starts along the path
        lead = np.asarray(flock.params.path_pos)[t0]
        np.testing.assert_array_equal(np.asarray(start.swarm.pos)[:, 0], lead)
        assert np.all(np.abs(np.asarray(start.swarm.pos) - lead[:, None]) <= np.array([10.0, 10.0, 2.5]) + 1e-5)
        run = flock.rollout(policy, state=start.swarm, record_positions=True)
    else:
        assert np.all(t0 == 0)
        ref = flock.reset()
        for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(start.swarm)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        run = flock.rollout(policy, record_positions=True)
    ref_pos, ref_alive = run.metrics["pos"], run.metrics["alive_mask"]
    assert ref_pos.shape == pos.shape == (steps, n_envs, scene.n_drones, 3)
    if rules == "default":
        np.testing.assert_array_equal(pos, ref_pos)  # every drone, every step, bit for bit
    else:
        # the same single steps bit for bit, but in this scan XLA may order the sequential loop's
        # partner sums another way (measured on an AVX2 CPU: 1.5e-8 at step 1, 3e-5 after 300
        # steps; a wrong action or order would part by tenths within a few steps)
        np.testing.assert_allclose(pos, ref_pos, rtol=0, atol=1e-4)
    np.testing.assert_array_equal(alive, ref_alive)
    # removal steps: FlockEnv's final record, and independently the first step its alive mask drops
    final = np.asarray(run.final_state.removed_at)
    np.testing.assert_array_equal(removed_at, np.where(ref_alive, -1, final[None]))
    gone = ~ref_alive
    first = np.where(gone.any(axis=0), t0[:, None] + gone.argmax(axis=0), -1)
    np.testing.assert_array_equal(removed_at[-1], first)
    assert np.sum(first[:, 1:] > t0[:, None]) > 0  # members crash mid-flight
    # dones: a removed member's from its removal on; everybody's at the episode end (path used up here)
    np.testing.assert_array_equal(agent_dones, ~alive[..., 1:] | all_done[..., None])
    t_after = t0[None] + np.arange(1, steps + 1)[:, None]
    np.testing.assert_array_equal(terminated, t_after >= STEPS)
    assert np.all(all_done[terminated])


@pytest.mark.parametrize("name", ["weights", "vector1", "vector2", "yawpitch"])
def test_spaces_match_the_approach(small, name):
    scene, path = small
    spec = approaches.get(name)
    env = FlockMultiAgentEnv(scene, path, approach=name, random_starts=False)
    assert isinstance(env, MultiAgentEnv)
    assert env.agents == [f"drone_{i}" for i in range(1, scene.n_drones)] and env.num_agents == scene.n_drones - 1
    assert env.name == f"jaxflock-{name}"
    obs, state = env.reset(jax.random.PRNGKey(0))
    assert sorted(obs) == sorted(env.agents)
    for a in env.agents:
        o, b = env.observation_space(a), env.action_space(a)
        assert o.shape == (spec.obs_size,) and o.dtype == jnp.float32
        assert b.shape == (spec.action_size,) and b.dtype == jnp.float32
        assert (b.low, b.high) == (spec.action_low, spec.action_high)
        assert obs[a].shape == o.shape and obs[a].dtype == jnp.float32
    np.testing.assert_array_equal(
        np.stack([obs[a] for a in env.agents]), np.asarray(jax.jit(spec.observe)(env.params, state.swarm))[1:]
    )
    keys = jax.random.split(jax.random.PRNGKey(1), env.num_agents)
    actions = {a: env.action_space(a).sample(k) for a, k in zip(env.agents, keys)}
    assert all(bool(env.action_space(a).contains(v)) for a, v in actions.items())
    obs, state, rewards, dones, infos = env.step(jax.random.PRNGKey(2), state, actions)
    assert sorted(dones) == sorted(env.agents + ["__all__"]) and sorted(rewards) == sorted(env.agents)
    assert int(state.step) == 1 and obs["drone_1"].shape == (spec.obs_size,)


def hand_made():
    """9 drones in a world with one obstacle; the leader flies +x at 0.1 per step.

    Drone 1 moves into the obstacle, 2 into the floor, 3 and 4 into each other,
    5 into the leader, 6 and 8 stay clear, 7 was removed before the step."""
    p = np.array(
        [
            [0.0, 0.0, 10.0],  # leader
            [5.0, 5.0, 10.0],  # obstacle at (5.5, 5, 10), radius 0.35: 0.5 -> 0.4 < 0.45
            [-5.0, 5.0, 0.15],  # floor: z 0.15 -> 0.05 < 0.1
            [-5.0, -5.0, 10.0],  # 3 and 4: 0.35 apart -> 0.15 < 0.2
            [-5.0, -4.65, 10.0],
            [0.35, 0.0, 10.0],  # leader contact: 0.35 -> 0.15 < 0.2
            [3.0, -4.0, 12.0],  # clear
            [-8.0, 8.0, 9.0],  # removed before
            [40.0, 0.0, 10.0],  # clear, far (negative reward)
        ]
    )
    d = np.array([[1, 0, 0], [1, 0, 0], [0, 0, -1], [0, 1, 0], [0, -1, 0], [-1, 0, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0]])
    scene = Scene(p, [[5.5, 5.0, 10.0]], [0.35], WorldConfig(), name="hand-made")
    path = LeaderPath(np.zeros(50, np.int8), p[0])
    params = jaxflock.build_params(scene, path)
    alive = np.ones(9, bool)
    alive[7] = False
    return p, d.astype(float), alive, params


def test_rewards_of_a_hand_made_state_follow_spec5():
    p, d, alive, params = hand_made()
    env = FlockMultiAgentEnv(params, approach="vector2", random_starts=False, episode_length=0)
    state = jaxmarl_env.FlockState(
        done=jnp.zeros((), bool),
        step=jnp.zeros((), jnp.int32),
        swarm=dynamics.make_state(params, p, d, alive, 0.0, 0.0, 0),
    )
    actions = {a: jnp.asarray(d[i + 1] * 0.7, jnp.float32) for i, a in enumerate(env.agents)}
    _, new, rewards, dones, infos = env.step_env(jax.random.PRNGKey(0), state, actions)
    moved = p + 0.1 * d  # every drone flies 0.1 along its (unit) direction
    expect = {1: -500.0, 2: -500.0, 3: -1000.0, 4: -1000.0, 5: -1000.0, 7: 0.0}
    for i in (6, 8):
        expect[i] = 20.0 - float(np.linalg.norm(moved[0] - moved[i]))
    for i, r in expect.items():
        assert float(rewards[f"drone_{i}"]) == pytest.approx(r, abs=1e-4), i
    assert expect[8] < 0
    np.testing.assert_array_equal(np.asarray(new.swarm.alive), [1, 0, 0, 0, 0, 0, 1, 0, 1])
    assert [bool(dones[f"drone_{i}"]) for i in range(1, 9)] == [True] * 8  # fewer than half alive: truncated
    assert bool(dones["__all__"]) and bool(infos["truncated"]) and not bool(infos["terminated"])
    np.testing.assert_array_equal(np.asarray(infos["removal_kind"]), [2, 1, 3, 3, 3, 0, 0, 0])
    # jaxmarl's step resets an ended episode
    _, reset, _, dones2, _ = env.step(jax.random.PRNGKey(0), state, actions)
    assert bool(dones2["__all__"]) and int(reset.step) == 0 and bool(np.all(np.asarray(reset.swarm.alive)))


def test_a_removed_member_is_done_and_stays_done():
    p, d, _, params = hand_made()
    keep = np.array([0, 1, 6, 8])  # the leader, the drone that hits the obstacle and two clear ones
    env = FlockMultiAgentEnv(params, approach="vector2", random_starts=False, episode_length=0)
    alive = np.zeros(9, bool)
    alive[keep] = True
    alive[[3, 4]] = True  # far apart from each other after moving them below
    p = p.copy()
    p[3], p[4] = [-20.0, -5.0, 10.0], [-20.0, 5.0, 10.0]
    state = jaxmarl_env.FlockState(
        done=jnp.zeros((), bool),
        step=jnp.zeros((), jnp.int32),
        swarm=dynamics.make_state(params, p, d, alive, 0.0, 0.0, 0),
    )
    actions = {a: jnp.asarray(d[i + 1], jnp.float32) for i, a in enumerate(env.agents)}
    step = jax.jit(env.step)
    for k in range(4):
        obs, state, rewards, dones, _ = step(jax.random.PRNGKey(k), state, actions)
        assert bool(dones["drone_1"]) and not bool(dones["__all__"]) and not bool(dones["drone_6"])
        assert float(rewards["drone_1"]) == (-500.0 if k == 0 else 0.0)
        assert bool(dones["drone_2"]) and float(rewards["drone_2"]) == 0.0  # removed before the episode's first step
        np.testing.assert_array_equal(np.asarray(obs["drone_1"]), 0.0)
        assert int(state.swarm.removed_at[1]) == 0 and int(state.step) == k + 1


def one_line_error(fn, *match):
    with pytest.raises(ValueError) as err:
        fn()
    text = str(err.value)
    assert "\n" not in text and all(m in text for m in match), text


def test_bad_inputs_give_one_line_value_errors(small):
    scene, path = small
    env = FlockMultiAgentEnv(scene, path, approach="vector2", random_starts=False)
    obs, state = env.reset(jax.random.PRNGKey(0))
    good = {a: jnp.zeros(3) for a in env.agents}
    key = jax.random.PRNGKey(1)
    missing = {a: v for a, v in good.items() if a != "drone_4"}
    for call in (env.step, env.step_env, jax.jit(env.step_env)):
        one_line_error(lambda: call(key, state, missing), "drone_4")
        one_line_error(lambda: call(key, state, {**good, "drone_3": jnp.zeros(2)}), "drone_3", "(2,)", "(3,)")
        one_line_error(lambda: call(key, state, {**good, "drone_0": jnp.zeros(3)}), "drone_0")
    one_line_error(lambda: env.step(key, state, {**good, "drone_5": np.array(list("abc"))}), "drone_5", "dtype")
    one_line_error(lambda: env.step(key, state, [good[a] for a in env.agents]), "dict")
    one_line_error(lambda: env.step(key, state.swarm, good), "FlockState")
    one_line_error(lambda: env.reset(jnp.zeros(3)), "key")
    batched = jaxflock.FlockEnv([scene, scene], path).params
    one_line_error(lambda: FlockMultiAgentEnv(batched), "one swarm")
    one_line_error(lambda: FlockMultiAgentEnv(scene, path, approach="central"), "central")
    one_line_error(lambda: FlockMultiAgentEnv(scene, path, approach="boids"), "boids")
    one_line_error(lambda: FlockMultiAgentEnv(scene, path, approach="nope"), "nope")
    one_line_error(lambda: FlockMultiAgentEnv(scene, path, episode_length=-1), "episode_length")
    one_line_error(lambda: FlockMultiAgentEnv("scene"), "source")


def test_concrete_actions_are_checked_on_their_values_and_traced_ones_kept_as_documented(small):
    # issue 34 class 9: NaN and out-of-box actions were taken silently
    scene, path = small
    env = FlockMultiAgentEnv(scene, path, approach="vector2", random_starts=False)
    _, state = env.reset(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    good = {a: jnp.full(3, 0.5) for a in env.agents}
    for call in (env.step, env.step_env):
        one_line_error(
            lambda: call(key, state, {**good, "drone_2": jnp.array([0.1, jnp.nan, 0.2])}), "drone_2", "finite"
        )
        one_line_error(lambda: call(key, state, {**good, "drone_3": np.array([5.0, 0.0, 0.0])}), "drone_3", "box")
        one_line_error(lambda: call(key, state, {**good, "drone_1": np.array([0.0, -np.inf, 0.0])}), "drone_1")
    # the box's own bounds pass
    env.step_env(key, state, {**good, "drone_1": np.array([-1.0, 1.0, 0.0], np.float32)})
    # inside jit, as docs/interop.md says: NaN keeps the drone's direction (as a zero vector does), 5 clips to 1
    step = jax.jit(env.step_env)
    i = env.agents.index("drone_2") + 1
    after = {
        name: step(key, state, {**good, "drone_2": jnp.asarray(v, jnp.float32)})[1].swarm
        for name, v in (
            ("nan", [jnp.nan] * 3),
            ("zero", [0.0] * 3),
            ("five", [5.0, 0.0, 0.0]),
            ("one", [1.0, 0.0, 0.0]),
        )
    }
    assert np.all(np.isfinite(np.asarray(after["nan"].pos)))
    np.testing.assert_array_equal(np.asarray(after["nan"].dir[i]), np.asarray(state.swarm.dir[i]))
    np.testing.assert_array_equal(np.asarray(after["nan"].pos), np.asarray(after["zero"].pos))
    np.testing.assert_array_equal(np.asarray(after["five"].pos), np.asarray(after["one"].pos))
