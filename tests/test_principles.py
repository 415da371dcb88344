"""Principle vectors against hand-computed cases and a brute-force loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import brute_principles

from jaxflock.sim import dynamics
from jaxflock.sim.params import build_params
from jaxflock.sim.paths import LeaderPath
from jaxflock.sim.scene import Scene
from jaxflock.task.approaches import weighted_directions


def params_for(starts, centres=np.zeros((0, 3)), radii=np.zeros(0)):
    scene = Scene(np.asarray(starts, float), np.asarray(centres, float).reshape(-1, 3), np.asarray(radii, float))
    return build_params(scene, LeaderPath([0] * 5, scene.starts[0]))


def state_for(params, pos, dirs, alive=None):
    alive = np.ones(len(pos), bool) if alive is None else alive
    return dynamics.make_state(
        params, jnp.asarray(pos, jnp.float32), jnp.asarray(dirs, jnp.float32), alive, 0.0, 0.0, 0
    )


def test_three_drones_by_hand():
    # leader at the origin flying +x; member 1 at (1,0,0) flying +y; member 2 at (0,2,0) flying +z;
    # one obstacle at (1,0,3), radius 0.5
    pos = [[0, 0, 0], [1, 0, 0], [0, 2, 0]]
    dirs = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    params = params_for(pos, [[1, 0, 3]], [0.5])
    p = np.asarray(state_for(params, pos, dirs).principles)
    # member 1: neighbours are the leader (d=1) and member 2 (d=sqrt 5), both < R=5
    np.testing.assert_allclose(p[1, 0], [0.05, -0.1, 0.05], atol=1e-7)  # mean v (0.05,0,0.05) - v_1 (0,0.1,0)
    np.testing.assert_allclose(p[1, 1], [-1, 1, 0], atol=1e-7)  # mean p (0,1,0) - p_1
    np.testing.assert_allclose(p[1, 2], [2, -2, 0], atol=1e-7)  # (1,0,0)-(0,0,0) + (1,0,0)-(0,2,0)
    np.testing.assert_allclose(p[1, 3], [-1, 0, 0], atol=1e-7)
    np.testing.assert_allclose(p[1, 4], [0, 0, -1], atol=1e-7)  # obstacle straight above at d=3
    # member 2: neighbours leader (d=2) and member 1 (d=sqrt 5)
    np.testing.assert_allclose(p[2, 0], [0.05, 0.05, -0.1], atol=1e-7)
    np.testing.assert_allclose(p[2, 1], [0.5, -2, 0], atol=1e-6)
    np.testing.assert_allclose(p[2, 2], [-1, 4, 0], atol=1e-6)
    np.testing.assert_allclose(p[2, 3], [0, -2, 0], atol=1e-7)
    np.testing.assert_allclose(p[2, 4], np.array([-1, 2, -3]) / np.sqrt(14), atol=1e-6)
    np.testing.assert_array_equal(p[0], 0)  # the leader has no principle vectors


def test_boids_direction_by_hand():
    pos = [[0, 0, 0], [3, 0, 0]]
    params = params_for(pos)
    state = state_for(params, pos, [[1, 0, 0], [1, 0, 0]])
    # member 1: only the leader, 3 units behind: ali 0, coh (-3,0,0), sep (3,0,0), lead (-3,0,0), avo 0
    w = jnp.array([0.5, 0.4, 0.3, 0.6, 0.7])
    d = np.asarray(weighted_directions(state, w))[1]
    u = 0.4 * np.array([-3, 0, 0]) + 0.3 * np.array([3, 0, 0]) + 0.6 * np.array([-3, 0, 0])
    expect = (np.array([1, 0, 0]) + u) / np.linalg.norm(np.array([1, 0, 0]) + u)
    np.testing.assert_allclose(d, expect, atol=1e-7)


def test_radius_is_strict():
    # 5.0 apart exactly: not neighbours; 4.99 apart: neighbours
    for gap, expect in [(5.0, 0.0), (4.99, -4.99)]:
        pos = [[0, 0, 0], [gap, 0, 0], [gap, 30, 0]]
        params = params_for(pos, [[gap, 35.0, 0]], [1.0])
        p = np.asarray(state_for(params, pos, [[1, 0, 0]] * 3).principles)
        assert p[1, 1, 0] == pytest.approx(expect, abs=1e-6)
        # obstacle exactly R=5 away from member 2: no avoidance
        np.testing.assert_array_equal(p[2, 4], 0.0)


def test_dead_drones_take_no_part():
    pos = [[0, 0, 0], [1, 0, 0], [2, 0, 0]]
    params = params_for(pos)
    p = np.asarray(state_for(params, pos, [[1, 0, 0]] * 3, alive=np.array([True, True, False])).principles)
    np.testing.assert_allclose(p[1, 1], [-1, 0, 0], atol=1e-7)  # only the leader is a neighbour
    np.testing.assert_array_equal(p[2], 0.0)


def test_coincident_drones_and_zero_vectors_give_no_nan():
    pos = [[1, 1, 1]] * 6  # everyone on one point, on top of an obstacle centre
    params = params_for(pos, [[1, 1, 1]], [0.5])
    state = state_for(params, pos, [[0, 0, 0]] * 6)
    assert np.all(np.isfinite(np.asarray(state.principles)))
    d = np.asarray(weighted_directions(state, jnp.ones(5)))
    assert np.all(np.isfinite(d))

    def total(p):
        s = dynamics.make_state(params, p, jnp.ones((6, 3)) / np.sqrt(3), jnp.ones(6, bool), 0.0, 0.0, 0)
        return jnp.sum(s.principles) + jnp.sum(weighted_directions(s, jnp.ones(5)))

    g = jax.grad(total)(jnp.asarray(pos, jnp.float32))
    assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("seed", range(8))
def test_random_swarms_match_brute_force_loop(seed):
    rng = np.random.default_rng(seed)
    n = 12
    pos = rng.uniform([40, -4, 5], [48, 4, 12], size=(n, 3))
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    alive = rng.random(n) < 0.8
    alive[0] = True
    centres = rng.uniform([38, -8, 2], [52, 8, 16], size=(25, 3))
    radii = rng.uniform(0.5, 3.0, 25)
    params = params_for(pos, centres, radii)
    pos32 = np.asarray(jnp.asarray(pos, jnp.float32), float)
    dirs32 = np.asarray(jnp.asarray(dirs, jnp.float32), float)
    got = np.asarray(state_for(params, pos32, dirs32, alive).principles)
    expect = brute_principles(pos32, dirs32, alive, 0.1, 5.0, centres.astype(np.float32).astype(float))
    np.testing.assert_allclose(got, expect, atol=2e-5)
