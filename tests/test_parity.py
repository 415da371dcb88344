"""Parity of the JAX environment with the PyBullet reference environment.

The reference uses PyBullet bodies and queries (broadphase overlaps,
narrowphase closest points, base poses) and its own float64 numpy maths.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import jaxflock
from jaxflock.parity import BulletFlockEnv
from jaxflock.parity.compare import replay, replay_statistical, replay_windows
from jaxflock.results.evaluation import Suite
from jaxflock.sim import dynamics
from jaxflock.sim.scene import Scene
from jaxflock.task import approaches
from jaxflock.task.policies import member_directions

pytestmark = pytest.mark.parity

TOL = 1e-5
AMBIGUOUS = 1e-4


@struct.dataclass
class LinearPolicy:
    """A deterministic policy whose action depends on every observation entry."""

    w: jax.Array
    approach: str = struct.field(pytree_node=False)

    def act(self, obs, key):
        spec = approaches.get(self.approach)
        u = jnp.tanh(obs @ self.w.astype(obs.dtype))
        lo, hi = spec.action_low, spec.action_high
        return lo + (u + 1) * 0.5 * (hi - lo)


def linear_policy(name, seed=0):
    spec = approaches.get(name)
    w = jax.random.normal(jax.random.PRNGKey(seed), (spec.obs_size, spec.action_size)) * 0.3
    return LinearPolicy(w, name)


@pytest.fixture(scope="module")
def world():
    scene = Scene.reference(750)
    bullet = BulletFlockEnv(scene, "test", visuals=False)
    env = jaxflock.FlockEnv(scene, "test")
    yield scene, env, bullet
    bullet.close()


def random_state(rng, scene, n):
    """A crowded, near-collision swarm inside the obstacle field (|p| < 128)."""
    centre = np.array([rng.uniform(35, 110), rng.uniform(-30, 30), rng.uniform(3, 30)])
    spread = rng.choice([0.6, 1.5, 4.0])
    pos = centre + rng.normal(scale=spread, size=(n, 3))
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    # a few head-on pairs about to touch, drones at obstacle surfaces and at the floor
    for k in range(1, n - 1, 7):
        pos[k + 1] = pos[k] + dirs[k] * rng.uniform(0.2, 0.45)
        dirs[k + 1] = -dirs[k]
    near = np.argsort(np.linalg.norm(scene.centres - centre, axis=1))[:3]
    for slot, k in enumerate(range(3, n, 9)):
        c, r = scene.centres[near[slot % 3]], scene.radii[near[slot % 3]]
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        pos[k] = c + u * (r + rng.uniform(0.1, 0.35))
        dirs[k] = -u
    for k in range(5, n, 11):
        pos[k, 2] = rng.uniform(0.1, 0.2)
        dirs[k] = [0.0, 0.0, -1.0]
    alive = rng.random(n) < 0.9
    alive[0] = True
    pos32 = np.asarray(jnp.asarray(pos, jnp.float32), np.float64)
    dirs32 = np.asarray(jnp.asarray(dirs, jnp.float32), np.float64)
    return pos32, dirs32, alive, rng.uniform(0, 2 * math.pi), rng.uniform(-0.4, 0.4), int(rng.integers(0, 6000))


def ambiguous_drones(scene, pos, new_pos, alive, R=5.0, rd=0.1):
    """Drones whose outcome hinges on a distance within 1e-4 of a threshold."""
    n = len(pos)
    amb = np.zeros(n, bool)
    dd = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    nd = np.linalg.norm(new_pos[:, None] - new_pos[None], axis=-1)
    both = alive[:, None] & alive[None, :] & ~np.eye(n, dtype=bool)
    amb |= np.any(both & (np.abs(dd - R) < AMBIGUOUS), axis=1)
    amb |= np.any(both & (np.abs(nd - 2 * rd) < AMBIGUOUS), axis=1)
    oc = np.linalg.norm(pos[:, None] - scene.centres[None], axis=-1)
    on = np.linalg.norm(new_pos[:, None] - scene.centres[None], axis=-1)
    amb |= np.any(np.abs(oc - R) < AMBIGUOUS, axis=1)
    amb |= np.any(np.abs(on - scene.radii[None] - rd) < AMBIGUOUS, axis=1)
    amb |= np.abs(new_pos[:, 2] - rd) < AMBIGUOUS
    return amb & alive


POLICIES = [jaxflock.BoidsPolicy.option(k) for k in (1, 2, 3, 4)] + [
    linear_policy(name, seed) for seed, name in enumerate(("weights", "central", "vector1", "vector2", "yawpitch"))
]


def test_one_step_from_many_random_states(world, record_property):
    scene, env, bullet = world
    params = env.params
    rng = np.random.default_rng(2024)
    step = jax.jit(lambda p, s, pol: dynamics.step(p, s, member_directions(pol, p, s, None)))
    checked = ambiguous = removals = 0
    n_states = 120
    for k in range(n_states):
        policy = POLICIES[k % len(POLICIES)]
        pos, dirs, alive, yaw, pitch, t = random_state(rng, scene, 30)
        state = dynamics.make_state(params, pos, dirs, alive, yaw, pitch, t)
        bullet.set_state(pos, dirs, alive, float(np.float32(yaw)), float(np.float32(pitch)), t)
        per = bullet.perceive()
        np.testing.assert_allclose(per["principles"], np.asarray(state.principles), atol=TOL, rtol=0)
        spec = approaches.get(policy.approach)
        np.testing.assert_allclose(
            bullet.observation(policy.approach, per), np.asarray(spec.observe(params, state)), atol=TOL, rtol=0
        )
        new, kinds = step(params, state, policy)
        bullet_kinds = bullet.step(policy)
        b_pos, b_dir = bullet.poses()
        amb = ambiguous_drones(scene, pos, np.asarray(new.pos, np.float64), alive)
        clear = ~amb
        np.testing.assert_array_equal(np.asarray(kinds)[clear], bullet_kinds[clear])
        np.testing.assert_array_equal(np.asarray(new.alive)[clear], bullet.alive[clear])
        moved = clear & alive
        np.testing.assert_allclose(b_pos[moved], np.asarray(new.pos)[moved], atol=TOL, rtol=0)
        np.testing.assert_allclose(b_dir[moved], np.asarray(new.dir)[moved], atol=TOL, rtol=0)
        assert float(new.yaw) == pytest.approx(bullet.yaw, abs=TOL) and int(new.t) == bullet.t
        checked += int(alive.sum())
        ambiguous += int(amb.sum())
        removals += int(np.sum(bullet_kinds > 0))
    record_property("ambiguous_drone_steps", ambiguous)
    print(
        f"\n{n_states} states, {checked} drone updates, {removals} removals, "
        f"{ambiguous} within {AMBIGUOUS} of a threshold (excluded)"
    )
    assert removals > n_states  # the states really were crowded and near collisions
    assert ambiguous <= 0.01 * checked


def test_boids_option4_test_scene_float32(world):
    """Float32 tracks the float64 reference until rounding, amplified by the
    swarm's own sensitivity, reaches 1e-3 (about step 200 here)."""
    scene, _, bullet = world
    policy = jaxflock.BoidsPolicy.option(4)  # float32 weights, used by all three runs
    report = replay(scene, "test", policy, steps=1000, bullet=bullet)
    err = report.position_error()
    horizon = 150
    assert err[:horizon].max() < 1e-3
    early = lambda evs: [e for e in evs if e[0] < horizon]  # noqa: E731
    assert early(report.jax.events()) == early(report.pybullet.events())
    # after that, float32 departs from PyBullet exactly as far as it departs from
    # the same JAX code in float64: the gap is rounding, not a dynamics mismatch
    start32 = jaxflock.FlockEnv(scene, "test").reset()
    with jax.enable_x64(True):
        env64 = jaxflock.FlockEnv(scene, "test")
        # the same start as the float32 run (and as PyBullet): float32-rounded positions
        start = dynamics.make_state(
            env64.params,
            np.asarray(start32.pos, np.float64),
            np.asarray(start32.dir),
            np.asarray(start32.alive),
            0.0,
            0.0,
            0,
        )
        run64 = env64.rollout(policy, steps=1000, state=start, record_positions=True)
        pos64 = np.asarray(run64.metrics["pos"], np.float64)
        alive64 = np.asarray(run64.metrics["alive_mask"])
    s = min(len(pos64), report.steps)
    both = report.jax.alive[:s] & alive64[:s]  # as position_error(): drones alive in both runs
    gap_to_64 = np.where(both, np.linalg.norm(report.jax.pos[:s] - pos64[:s], axis=-1), 0.0).max(axis=1)
    # while the two float64 engines still agree (the amended avoidance makes the flock part
    # them sooner: 1e-13 at step 100, 1e-7 at step 300 here), float32's gap to either is the same
    both64 = report.pybullet.alive[:s] & alive64[:s]
    gap64 = np.where(both64, np.linalg.norm(report.pybullet.pos[:s] - pos64[:s], axis=-1), 0.0).max(axis=1)
    agree = int(np.argmax(gap64 > 1e-6)) if (gap64 > 1e-6).any() else s
    assert agree > horizon + 100, agree
    np.testing.assert_allclose(err[horizon:agree], gap_to_64[horizon:agree], rtol=1e-3, atol=1e-5)


def test_member_touching_the_leader_in_both_engines(world):
    # member 1 flies head-on at the leader; both engines remove the member, keep the leader
    scene, env, bullet = world
    pos = np.array(scene.starts, float)
    pos[0] = [40.0, 45.0, 20.0]  # outside the field's y range: no obstacle near
    pos[1] = pos[0] + [0.25, 0, 0]
    pos[2:] = pos[0] + np.stack([np.zeros(28), 1.0 + np.arange(28), np.zeros(28)], axis=1)  # 1 apart in y
    dirs = np.tile([1.0, 0, 0], (30, 1))
    dirs[1] = [-1.0, 0, 0]
    alive = np.ones(30, bool)
    state = dynamics.make_state(env.params, pos, dirs, alive, 0.0, 0.0, 0)
    new, kinds = jax.jit(dynamics.step)(env.params, state, jnp.asarray(dirs, state.dir.dtype))
    bullet.set_state(pos, dirs, alive, 0.0, 0.0, 0)
    b_kinds = bullet.step_directions(dirs)
    assert int(kinds[1]) == dynamics.DRONE and int(kinds[0]) == dynamics.NONE
    np.testing.assert_array_equal(np.asarray(kinds), b_kinds)
    assert bullet.alive[0] and not bullet.alive[1] and not bullet.done and not bool(new.done)


@pytest.mark.slow  # minutes: the full suite's, not the fast lane's
def test_boids_option4_whole_test_episode_float64_resync_windows(world):
    """SPEC 6.2: the whole 6,706-step episode in windows of 100 steps, every
    window event for event and to 1e-6 (the full grid is in docs/parity.md)."""
    scene, _, bullet = world
    with jax.enable_x64(True):
        report = replay_windows(scene, "test", jaxflock.BoidsPolicy.option(4), window=100, bullet=bullet)
    assert report.precision == "float64"
    steps = sum(r["steps"] for r in report.rows)
    assert steps == len(jaxflock.load_path("test"))  # the leader flew the whole path
    assert report.windows == 68 and report.agree, report.to_json()["first_disagreeing_window"]
    assert report.max_window_position_error < 1e-6
    # drones avoiding drones (SPEC 3.3 as amended) lose fewer: 6 removals here, 10+ before
    assert sum(len(r["events_jax"]) for r in report.rows) >= 4
    assert report.jax.alive[:, 0].all()


def test_resync_windows_catch_a_dynamics_mismatch():
    # a reference engine with a 1 % larger perception radius: the windows must disagree
    scene = Scene.reference(750)
    wider = Scene(scene.starts, scene.centres, scene.radii, dataclasses.replace(scene.world, perception_radius=5.05))
    with jax.enable_x64(True), BulletFlockEnv(wider, "test", visuals=False) as other:
        report = replay_windows(scene, "test", jaxflock.BoidsPolicy.option(2), window=100, steps=300, bullet=other)
    assert not report.agree and report.max_window_position_error > 1e-6


def test_conditioning_control_tells_rounding_from_a_mismatch():
    """A window parting on positions alone gets JAX's own one-ulp rerun as a
    control: a correct engine parts no farther than it, one with a perception
    radius 2e-5 larger parts a million times farther."""
    scene = Scene.reference(750)
    policy = jaxflock.BoidsPolicy.option(2)
    with jax.enable_x64(True):
        # a tolerance below rounding: every window parts on positions, none on events
        same = replay_windows(scene, "test", policy, window=50, steps=150, tolerance=1e-15)
        wider = Scene(
            scene.starts, scene.centres, scene.radii, dataclasses.replace(scene.world, perception_radius=5.0001)
        )
        with BulletFlockEnv(wider, "test", visuals=False) as other:
            mismatch = replay_windows(scene, "test", policy, window=50, steps=100, bullet=other)
    assert all(r["events_agree"] and r["control_error"] is not None for r in same.rows)
    for r in same.rows:
        assert 0 < r["control_error"] < 1e-11 and r["max_position_error"] <= r["control_error"]
    assert all(r["control_error"] is not None for r in mismatch.rows)
    for r in mismatch.rows:
        assert r["max_position_error"] > 1e6 * r["control_error"]
    # windows that agree are not rerun
    quiet = replay_windows(scene, "test", policy, window=50, steps=50, tolerance=1e-3)
    assert quiet.rows[0]["agree"] and quiet.rows[0]["control_error"] is None


def test_statistical_check_reports_paired_differences():
    # two scenes, 200 steps: the structure and that identical dynamics give intervals around 0
    suite = Suite.named("test", scenes=3, n_drones=10)
    report = replay_statistical(suite, jaxflock.BoidsPolicy.option(4), steps=200)
    assert len(report.per_scene) == 3 and [r["scene"] for r in report.per_scene] == [10_000, 10_001, 10_002]
    for m in ("alive_end", "mean_leader_distance"):
        p = report.paired[m]
        assert p["n"] == 3 and p["ci_low"] <= p["mean"] <= p["ci_high"]
        diffs = [r[f"{m}_jax"] - r[f"{m}_pybullet"] for r in report.per_scene]
        assert p["mean"] == pytest.approx(np.mean(diffs))
    assert report.precision == "float32"
    # the first 200 float32 steps track float64 closely: leader distances agree to 1e-2
    for r in report.per_scene:
        assert r["mean_leader_distance_jax"] == pytest.approx(r["mean_leader_distance_pybullet"], abs=1e-2)


@pytest.mark.parametrize("avoidance, steps", [("obstacles", 600), ("drones", 250)])
def test_boids_option2_float64_free_run_event_for_event(world, avoidance, steps):
    # a longer, collision-rich stretch; past ~700 steps (obstacles-only avoidance) the
    # swarm's sensitivity lifts float64 rounding (1e-16) to visible differences; drones
    # in the avoidance vector (the default) part the engines sooner: 1e-7 by step 300
    scene, _, bullet = world
    with jax.enable_x64(True):
        rules = jaxflock.Rules(avoidance=avoidance)
        reuse = bullet if rules == bullet.rules else None  # the module's world follows the default rules
        report = replay(scene, "test", jaxflock.BoidsPolicy.option(2), steps=steps, bullet=reuse, rules=rules)
    assert report.jax.events() == report.pybullet.events() and len(report.jax.events()) >= 3
    assert report.max_position_error < 1e-4


def test_learned_style_policies_replay_alike_float64(world):
    scene, _, bullet = world
    with jax.enable_x64(True):
        for name in ("vector2", "weights", "yawpitch"):
            report = replay(scene, "test", linear_policy(name, 3), steps=120, bullet=bullet)
            assert report.events_agree and report.max_position_error < 1e-9, name
