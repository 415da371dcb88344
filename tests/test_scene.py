"""Scenes: the paper's reference layout, random layouts, validation."""

import jax
import numpy as np
import pytest

from jaxflock.sim.scene import Scene, WorldConfig


def test_reference_leader_start_matches_the_paper():
    s = Scene.reference(750)
    np.testing.assert_allclose(s.starts[0], [-2.5092, 9.0143, 8.6600], atol=5e-5)


def test_reference_layout_equals_an_independent_legacy_generator():
    # same legacy MT19937 stream through RandomState, drawn the way SPEC 1 describes
    n, m = 30, 1500
    rs = np.random.RandomState(42)
    starts = np.array([[rs.uniform(-10, 10), rs.uniform(-10, 10), rs.uniform(5, 10)] for _ in range(n)])
    rs = np.random.RandomState(42)
    centres = np.array([[10 + rs.uniform(20, 1200), rs.uniform(-40, 40), rs.uniform(0, 40)] for _ in range(m)])
    radii = rs.uniform(0.5, 3.0, m)
    s = Scene.reference(m, n_drones=n)
    np.testing.assert_array_equal(s.starts, starts)
    np.testing.assert_array_equal(s.centres, centres)
    np.testing.assert_array_equal(s.radii, radii)


def test_smaller_fields_share_centres_but_not_radii():
    big, mid = Scene.reference(1500), Scene.reference(750)
    np.testing.assert_array_equal(mid.centres, big.centres[:750])
    assert not np.array_equal(mid.radii, big.radii[:750])
    assert Scene.reference(0).n_obstacles == 0


def test_reference_does_not_disturb_the_callers_numpy_stream():
    np.random.seed(7)
    a = np.random.random()
    np.random.seed(7)
    Scene.reference(10)
    assert np.random.random() == a


def test_reference_field_lies_in_the_spec_box():
    s = Scene.reference(1500)
    assert s.centres[:, 0].min() >= 30 and s.centres[:, 0].max() <= 1210
    assert np.abs(s.centres[:, 1]).max() <= 40 and s.centres[:, 2].min() >= 0 and s.centres[:, 2].max() <= 40
    assert s.radii.min() >= 0.5 and s.radii.max() <= 3.0


def test_random_layout_is_deterministic_per_key_and_in_its_boxes():
    a = Scene.random(jax.random.PRNGKey(3), 400)
    b = Scene.random(jax.random.PRNGKey(3), 400)
    c = Scene.random(jax.random.PRNGKey(4), 400)
    np.testing.assert_array_equal(a.centres, b.centres)
    np.testing.assert_array_equal(a.starts, b.starts)
    assert not np.array_equal(a.centres, c.centres)
    assert a.starts[:, 2].min() >= 5 and a.starts[:, 2].max() <= 10
    assert a.centres[:, 0].min() >= 30 and a.centres[:, 0].max() <= 1210


def test_clearing_drops_exactly_the_obstacles_near_the_path():
    traj = np.stack([np.linspace(0, 600, 6001), np.zeros(6001), np.full(6001, 20.0)], axis=1)
    full = Scene.random(jax.random.PRNGKey(0), 1500)
    cleared = Scene.random(jax.random.PRNGKey(0), 1500, clear_path=traj, clearance=2.0)
    # brute force: distance from each centre to the straight segment
    c = full.centres
    x = np.clip(c[:, 0], 0, 600)
    d = np.sqrt((c[:, 0] - x) ** 2 + c[:, 1] ** 2 + (c[:, 2] - 20) ** 2) - full.radii
    keep = d >= 2.0 + 0.05
    np.testing.assert_array_equal(cleared.centres, c[keep])
    assert 0 < cleared.n_obstacles < 1500


@pytest.mark.parametrize("bad", [-1, 2.5, "many", True])
def test_bad_obstacle_counts(bad):
    with pytest.raises(ValueError, match="obstacles"):
        Scene.reference(bad)


def test_too_few_drones():
    with pytest.raises(ValueError, match="n_drones must be >= 2"):
        Scene.reference(10, n_drones=1)
    with pytest.raises(ValueError, match="at least 2 drones"):
        Scene(np.zeros((1, 3)), np.zeros((0, 3)), np.zeros(0))


@pytest.mark.parametrize(
    "field,value",
    [("speed", 0.0), ("speed", -0.1), ("perception_radius", 0), ("drone_radius", -1.0), ("turn_rate", float("nan"))],
)
def test_non_positive_constants(field, value):
    with pytest.raises(ValueError, match=field):
        WorldConfig(**{field: value})


def test_non_positive_obstacle_radius():
    with pytest.raises(ValueError, match="radii must be positive"):
        Scene(np.zeros((2, 3)), np.zeros((1, 3)), np.array([0.0]))


def test_a_key_draws_one_random_scene_in_either_precision():
    # under jax_enable_x64 the draws were float64 ones: PRNGKey(10000 + k) named other scenes there
    from jaxflock.sim.paths import LeaderPath

    path = LeaderPath.load("test").trajectory()
    f32 = Scene.random(jax.random.PRNGKey(10_000), 50, n_drones=6, clear_path=path)
    with jax.enable_x64(True):
        f64 = Scene.random(jax.random.PRNGKey(10_000), 50, n_drones=6, clear_path=path)
    np.testing.assert_array_equal(f64.starts, f32.starts)
    np.testing.assert_array_equal(f64.centres, f32.centres)
    np.testing.assert_array_equal(f64.radii, f32.radii)
