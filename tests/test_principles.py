"""Principle vectors against hand-computed cases and a brute-force loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import brute_principles

from jaxflock.sim import dynamics
from jaxflock.sim.params import build_params
from jaxflock.sim.paths import LeaderPath
from jaxflock.sim.rules import Rules
from jaxflock.sim.scene import Scene
from jaxflock.task.approaches import weighted_directions


def params_for(starts, centres=np.zeros((0, 3)), radii=np.zeros(0), avoidance="drones"):
    scene = Scene(np.asarray(starts, float), np.asarray(centres, float).reshape(-1, 3), np.asarray(radii, float))
    return build_params(scene, LeaderPath([0] * 5, scene.starts[0]), rules=Rules(avoidance=avoidance))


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
    params = params_for(pos, [[1, 0, 3]], [0.5], avoidance="obstacles")  # the pre-amendment vector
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


@pytest.mark.parametrize("avoidance", ["drones", "bodies"])
def test_the_amended_avoidance_by_hand(avoidance):
    """SPEC 3.3 as amended: member 1 at (1,0,0) steers away from the obstacle (1,0,3)
    at d = 3, the leader at d = 1 and member 2 at d = sqrt 5; with ``bodies`` also
    from the plane's base (0,0,0), at d = 1 (the floor box's, at (700,0,0), is far)."""
    pos = [[0, 0, 0], [1, 0, 0], [0, 2, 0]]
    dirs = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    p = np.asarray(state_for(params_for(pos, [[1, 0, 3]], [0.5], avoidance), pos, dirs).principles)
    r5 = np.sqrt(5.0)
    a = (
        np.array([0, 0, -3]) / 3 * (5 - 3) / 5  # the obstacle
        + np.array([1, 0, 0]) / 1 * (5 - 1) / 5  # the leader
        + np.array([1, -2, 0]) / r5 * (5 - r5) / 5  # member 2
    )
    if avoidance == "bodies":
        a = a + np.array([1, 0, 0]) / 1 * (5 - 1) / 5  # plane.urdf's base at the origin
    np.testing.assert_allclose(p[1, 4], a / np.linalg.norm(a), atol=1e-6)
    np.testing.assert_allclose(
        p[1, :4],
        np.asarray(state_for(params_for(pos, [[1, 0, 3]], [0.5], "obstacles"), pos, dirs).principles)[1, :4],
        atol=0,
    )
    assert np.all(p[0] == 0)  # the leader has no principle vectors


def test_a_drone_on_top_of_another_adds_nothing_to_avoidance():
    pos = [[0, 0, 0], [5.0, 0, 9], [5.0, 0, 9]]  # members 1 and 2 coincide, nothing else within R
    dirs = [[1, 0, 0]] * 3
    p = np.asarray(state_for(params_for(pos), pos, dirs).principles)
    assert np.all(np.isfinite(p)) and np.all(p[1:, 4] == 0)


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


@pytest.mark.parametrize("avoidance", ["obstacles", "drones", "bodies"])
@pytest.mark.parametrize("seed", range(8))
def test_random_swarms_match_brute_force_loop(seed, avoidance):
    rng = np.random.default_rng(seed)
    n = 12
    low = [-3, -4, 0.5] if avoidance == "bodies" else [40, -4, 5]  # around plane.urdf's base, for the bodies
    pos = rng.uniform(low, np.asarray(low) + [8, 8, 7], size=(n, 3))
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    alive = rng.random(n) < 0.8
    alive[0] = True
    centres = rng.uniform(np.asarray(low) - [2, 4, 3], np.asarray(low) + [12, 12, 11], size=(25, 3))
    radii = rng.uniform(0.5, 3.0, 25)
    params = params_for(pos, centres, radii, avoidance)
    pos32 = np.asarray(jnp.asarray(pos, jnp.float32), float)
    dirs32 = np.asarray(jnp.asarray(dirs, jnp.float32), float)
    got = np.asarray(state_for(params, pos32, dirs32, alive).principles)
    expect = brute_principles(pos32, dirs32, alive, 0.1, 5.0, centres.astype(np.float32).astype(float), avoidance)
    np.testing.assert_allclose(got, expect, atol=2e-5)
    if avoidance != "obstacles":  # the modes differ here, so each match is the mode's own
        other = brute_principles(pos32, dirs32, alive, 0.1, 5.0, centres.astype(np.float32).astype(float), "obstacles")
        assert np.abs(other[:, 4] - expect[:, 4]).max() > 1e-3
