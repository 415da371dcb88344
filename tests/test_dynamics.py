"""The synchronous step (SPEC 3) on hand-built situations."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflock.sim import dynamics
from jaxflock.sim.params import build_params
from jaxflock.sim.paths import LeaderPath
from jaxflock.sim.scene import Scene

X = np.array([1.0, 0, 0])


def setup(pos, dirs, codes=(0,) * 20, centres=np.zeros((0, 3)), radii=np.zeros(0), alive=None):
    pos = np.asarray(pos, float)
    scene = Scene(pos, np.asarray(centres, float).reshape(-1, 3), np.asarray(radii, float))
    params = build_params(scene, LeaderPath(list(codes), pos[0]))
    alive = np.ones(len(pos), bool) if alive is None else alive
    state = dynamics.make_state(
        params, jnp.asarray(pos, jnp.float32), jnp.asarray(dirs, jnp.float32), alive, 0.0, 0.0, 0
    )
    return params, state


step = jax.jit(dynamics.step)


@pytest.mark.parametrize("code,dyaw,dpitch", [(0, 0, 0), (1, 0, 1), (2, -1, 0), (3, 0, -1), (4, 1, 0)])
def test_leader_codes(code, dyaw, dpitch):
    params, state = setup([[0, 0, 10], [0, 20, 10]], [X, X], codes=[code] * 3)
    new, _ = step(params, state, state.dir)
    yaw = (dyaw * 0.01) % (2 * math.pi)
    pitch = (dpitch * 0.01) % (2 * math.pi)
    assert float(new.yaw) == pytest.approx(yaw, abs=1e-6)
    assert float(new.pitch) == pytest.approx(pitch, abs=1e-6)
    heading = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    np.testing.assert_allclose(np.asarray(new.pos[0]), np.array([0, 0, 10]) + 0.1 * heading, atol=1e-6)
    np.testing.assert_allclose(np.asarray(new.dir[0]), heading, atol=1e-6)


def test_members_move_along_given_directions_and_dead_ones_stay():
    pos = [[0, 0, 10], [0, 20, 10], [0, -20, 10]]
    params, state = setup(pos, [X, X, X], alive=np.array([True, True, False]))
    dirs = jnp.asarray([[1, 0, 0], [0, 0, 1], [0, 1, 0]], jnp.float32)
    new, kinds = step(params, state, dirs)
    np.testing.assert_allclose(np.asarray(new.pos[1]), [0, 20, 10.1], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(new.pos[2]), np.asarray(state.pos[2]))
    np.testing.assert_array_equal(np.asarray(kinds), 0)


def test_floor_obstacle_and_drone_collisions():
    pos = [[0, 0, 10], [0, 20, 0.15], [50, 0, 10], [80, 0, 10], [80.25, 0, 10], [100, 0, 10]]
    dirs = [X, [0, 0, -1], X, X, -X, X]
    # obstacle (radius 1) ahead of drone 2: after its move, 1.05 from the centre < 1 + 0.1
    centres = [[50 + 0.1 + 1.05, 0, 10]]
    params, state = setup(pos, dirs, centres=centres, radii=[1.0])
    new, kinds = step(params, state, state.dir)
    np.testing.assert_array_equal(
        np.asarray(kinds), [0, dynamics.FLOOR, dynamics.OBSTACLE, dynamics.DRONE, dynamics.DRONE, 0]
    )
    np.testing.assert_array_equal(np.asarray(new.alive), [True, False, False, False, False, True])
    np.testing.assert_array_equal(np.asarray(new.removed_at), [-1, 0, 0, 0, 0, -1])
    assert not bool(new.done)
    # removed drones are frozen from then on
    later, kinds2 = step(params, new, new.dir)
    np.testing.assert_array_equal(np.asarray(later.pos[1:5]), np.asarray(new.pos[1:5]))
    np.testing.assert_array_equal(np.asarray(kinds2), 0)


def test_drone_collision_takes_precedence_over_obstacle():
    pos = [[0, 0, 10], [50, 0, 10], [50.25, 0, 10]]
    centres = [[50.125, 0, 10.9]]  # both drones end up inside its collision shell too
    params, state = setup(pos, [X, X, -X], centres=centres, radii=[1.0])
    _, kinds = step(params, state, state.dir)
    np.testing.assert_array_equal(np.asarray(kinds), [0, dynamics.DRONE, dynamics.DRONE])


def test_leader_collision_and_path_end_end_the_episode():
    params, state = setup([[0, 0, 0.15], [0, 20, 10]], [[0, 0, -1], X], codes=[3] * 5)
    # pitch down at the floor: leader at z=0.15 heading (1,0,0) -> not below; force heading down
    state = state.replace(pitch=jnp.float32(-math.pi / 2 + 0.01))
    new, kinds = step(params, state, state.dir)
    assert int(kinds[0]) == dynamics.FLOOR and bool(new.done)
    frozen, kinds = step(params, new, new.dir)
    np.testing.assert_array_equal(np.asarray(frozen.pos), np.asarray(new.pos))
    assert int(frozen.t) == int(new.t) and not np.any(np.asarray(kinds))

    params, state = setup([[0, 0, 10], [0, 20, 10]], [X, X], codes=[0, 0, 0])
    for t in range(3):
        assert not bool(state.done)
        state, _ = step(params, state, state.dir)
    assert bool(state.done) and int(state.t) == 3


def test_update_is_synchronous_and_order_free():
    rng = np.random.default_rng(0)
    pos = rng.uniform([0, -3, 8], [6, 3, 12], size=(10, 3))
    pos[0] = [3, 0, 10]
    dirs = np.tile(X, (10, 1))
    params, state = setup(pos, dirs)
    w = jnp.array([0.4, 0.8, 0.2, 0.5, 0.6])
    from jaxflock.task.approaches import weighted_directions

    new, _ = step(params, state, weighted_directions(state, w))
    perm = np.concatenate([[0], rng.permutation(np.arange(1, 10))])
    params_p, state_p = setup(pos[perm], dirs[perm])
    new_p, _ = step(params_p, state_p, weighted_directions(state_p, w))
    np.testing.assert_allclose(np.asarray(new_p.pos), np.asarray(new.pos)[perm], atol=1e-6)
    # every member's direction came from the snapshot at t: recompute from the old state by hand
    old = np.asarray(state.principles)
    for i in range(1, 10):
        v = dirs[i] + old[i].T @ np.asarray(w)
        np.testing.assert_allclose(np.asarray(new.dir[i]), v / np.linalg.norm(v), atol=1e-6)


def test_direction_below_threshold_keeps_old_heading():
    pos = [[0, 0, 10], [0, 20, 10]]
    params, state = setup(pos, [X, [0, 1, 0]])
    from jaxflock.task.approaches import _steer_vector

    dirs = _steer_vector(params, state, jnp.zeros((2, 3)))
    np.testing.assert_allclose(np.asarray(dirs[1]), [0, 1, 0])
    new, _ = step(params, state, dirs)
    assert np.all(np.isfinite(np.asarray(new.pos)))


def test_member_touching_the_leader_is_removed_and_the_leader_flies_on():
    # member 1 flies head-on at the leader from 0.25 ahead; member 2 is far off
    pos = [[10, 0, 10], [10.25, 0, 10], [0, 30, 10]]
    params, state = setup(pos, [X, -X, X], codes=[0] * 10)
    new, kinds = step(params, state, jnp.asarray([X, -X, X], jnp.float32))
    # hand: leader at 10.1, member at 10.15: 0.05 apart < 0.2
    np.testing.assert_array_equal(np.asarray(kinds), [dynamics.NONE, dynamics.DRONE, dynamics.NONE])
    np.testing.assert_array_equal(np.asarray(new.alive), [True, False, True])
    assert not bool(new.done) and int(new.removal_kind[0]) == dynamics.NONE
    np.testing.assert_allclose(np.asarray(new.pos[0]), [10.1, 0, 10], atol=1e-6)
    later, _ = step(params, new, new.dir)
    assert bool(later.alive[0]) and int(later.t) == 2


def test_two_members_touching_each_other_are_both_removed_beside_the_leader():
    # two members meet head-on right next to the leader: both go, the leader stays
    pos = [[10, 0, 10], [10.1, 0.12, 10], [10.4, 0.12, 10]]
    params, state = setup(pos, [X, X, -X], codes=[0] * 10)
    new, kinds = step(params, state, jnp.asarray([X, X, -X], jnp.float32))
    np.testing.assert_array_equal(np.asarray(kinds), [dynamics.NONE, dynamics.DRONE, dynamics.DRONE])
    assert bool(new.alive[0]) and not bool(new.done)


def test_leader_hitting_an_obstacle_ends_the_episode():
    pos = [[10, 0, 10], [0, 30, 10]]
    params, state = setup(pos, [X, X], codes=[0] * 10, centres=[[11.15, 0, 10]], radii=[1.0])
    new, kinds = step(params, state, state.dir)
    assert int(kinds[0]) == dynamics.OBSTACLE and not bool(new.alive[0]) and bool(new.done)
