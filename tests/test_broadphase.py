"""The obstacle grid against brute force over all obstacles, on many random fields."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import brute_nearest_obstacles, brute_obstacle_hits, near_threshold

from jaxflock.sim import broadphase, contacts, dynamics
from jaxflock.sim.params import build_params
from jaxflock.sim.paths import LeaderPath
from jaxflock.sim.perception import sense
from jaxflock.sim.principles import avoidance
from jaxflock.sim.scene import Scene, WorldConfig
from jaxflock.task.approaches import nearest_features

R, RD = 5.0, 0.1


def random_field(seed: int, m: int, world=WorldConfig()):
    rng = np.random.default_rng(seed)
    lo = np.array([b[0] for b in world.field_box])
    hi = np.array([b[1] for b in world.field_box])
    # a short field so obstacles are dense and cells are crowded
    hi = lo + (hi - lo) * np.array([0.08, 1.0, 1.0])
    centres = lo + rng.random((m, 3)) * (hi - lo)
    radii = rng.uniform(*world.obstacle_radius_range, size=m)
    starts = np.array([[0.0, 0.0, 8.0], [1.0, 0.0, 8.0]])
    return Scene(starts, centres, radii, world)


def query_points(scene, rng, n=600):
    lo = scene.centres.min(axis=0) - 8 if scene.n_obstacles else np.array([20.0, -45, -5])
    hi = scene.centres.max(axis=0) + 8 if scene.n_obstacles else np.array([140.0, 45, 45])
    pts = [lo + rng.random((n // 3, 3)) * (hi - lo)]
    if scene.n_obstacles:
        # points just inside / outside the collision and avoidance thresholds of random obstacles
        k = rng.integers(0, scene.n_obstacles, n // 3)
        u = rng.normal(size=(n // 3, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        shell = np.where(rng.random(n // 3) < 0.5, scene.radii[k] + RD, R) + rng.uniform(-0.05, 0.05, n // 3)
        pts.append(scene.centres[k] + u * shell[:, None])
    # points on cell boundaries and far outside the grid
    params = build_params(scene, LeaderPath([0], scene.starts[0]))
    origin = np.asarray(params.grid.origin, float)
    cell = 1.0 / float(params.grid.inv_cell)
    ijk = rng.integers(0, 6, size=(n // 6, 3))
    pts.append(origin + ijk * cell)
    pts.append(rng.normal(scale=3000.0, size=(n // 6, 3)))
    return np.concatenate(pts), params


SEEDS_AND_COUNTS = [(s, m) for s, m in zip(range(24), [0, 1, 2, 7, 30, 120, 400, 1500] * 3)]


@pytest.mark.parametrize("seed,m", SEEDS_AND_COUNTS)
def test_candidates_include_every_obstacle_within_reach(seed, m):
    scene = random_field(seed, m)
    pts, params = query_points(scene, np.random.default_rng(seed))
    cand = np.asarray(broadphase.candidates(params.grid, jnp.asarray(pts, jnp.float32)))
    reach = max(R, (scene.radii.max() if m else 0) + RD)
    for p, row in zip(pts, cand):
        if m == 0:
            assert np.all(row == 0)  # the padding row only
            continue
        d = np.linalg.norm(scene.centres - p, axis=1)
        must = set(np.flatnonzero(d < reach).tolist())
        assert must <= set(row.tolist()), f"point {p} misses obstacles {must - set(row.tolist())}"


@pytest.mark.parametrize("seed,m", SEEDS_AND_COUNTS[::2])
def test_avoidance_collisions_and_nearest_match_brute_force(seed, m):
    scene = random_field(100 + seed, m)
    pts, params = query_points(scene, np.random.default_rng(seed), n=300)
    pos = jnp.asarray(pts, jnp.float32)
    sur = sense(pos, params.grid, params.centres, params.radii)
    avo = np.asarray(avoidance(sur, R))
    alive = jnp.ones(len(pts), bool)
    kinds = np.asarray(contacts.sphere_kinds(params.drone_radius, sur, pos, alive))
    state = dynamics.make_state(params, pos, jnp.tile(jnp.array([1.0, 0, 0]), (len(pts), 1)), alive, 0.0, 0.0, 0)
    _, nearest = nearest_features(params, state)
    nearest = np.asarray(nearest)
    p32 = np.asarray(pos, np.float64)  # compare on the float32 positions the JAX side used
    hits = brute_obstacle_hits(p32, scene.centres, scene.radii, RD)
    obstacle_flag = kinds == dynamics.OBSTACLE
    d_all = np.linalg.norm(p32[:, None, :] - scene.centres[None], axis=-1) if m else np.zeros((len(pts), 0))
    ambiguous = near_threshold(d_all - scene.radii[None], RD).any(axis=1) if m else np.zeros(len(pts), bool)
    ambiguous |= near_threshold(d_all, R).any(axis=1) if m else False
    # drone-drone hits among the query points take precedence; ignore those rows
    drone_rows = kinds == dynamics.DRONE
    clean = ~ambiguous & ~drone_rows
    np.testing.assert_array_equal(obstacle_flag[clean], hits[clean])
    for i in np.flatnonzero(~ambiguous):
        a = np.zeros(3)
        for c in scene.centres:
            d = np.linalg.norm(p32[i] - c)
            if 0 < d < R:
                a += (p32[i] - c) / d * (R - d) / R
        na = np.linalg.norm(a)
        expect = a / na if na > 1e-12 else np.zeros(3)
        np.testing.assert_allclose(avo[i], expect, atol=2e-5)
        np.testing.assert_allclose(nearest[i], brute_nearest_obstacles(p32[i], scene.centres, R), atol=2e-5)
    assert ambiguous.mean() < 0.2


def test_cell_lists_equal_brute_force_per_cell():
    scene = random_field(7, 300)
    spec = broadphase.GridSpec.covering(scene.centres.min(0), scene.centres.max(0), R, 10.0)
    lists, needed = broadphase.cell_lists(spec, scene.centres)
    assert lists.shape == (spec.n_cells, needed)
    origin = np.asarray(spec.origin)
    for flat in np.random.default_rng(0).integers(0, spec.n_cells, 300):
        i, rem = divmod(int(flat), spec.dims[1] * spec.dims[2])
        j, k = divmod(rem, spec.dims[2])
        lo = origin + np.array([i, j, k]) * spec.cell_size
        hi = lo + spec.cell_size
        gap = np.maximum(np.maximum(lo - scene.centres, scene.centres - hi), 0)
        expect = np.flatnonzero(np.linalg.norm(gap, axis=1) <= R + broadphase.SLACK)
        got = lists[flat][lists[flat] < scene.n_obstacles]
        np.testing.assert_array_equal(np.sort(got), expect)


def test_capacity_too_small_is_an_error_not_a_silent_drop():
    scene = random_field(3, 500)
    spec = broadphase.GridSpec.covering(scene.centres.min(0), scene.centres.max(0), R, 10.0)
    _, needed = broadphase.cell_lists(spec, scene.centres)
    assert needed > 1
    with pytest.raises(broadphase.GridCapacityError, match=str(needed)):
        broadphase.cell_lists(spec, scene.centres, capacity=needed - 1)
    lists, _ = broadphase.cell_lists(spec, scene.centres, capacity=needed + 3)
    assert lists.shape[1] == needed + 3


def test_grid_capacity_of_reference_fields_stays_small():
    # the per-drone obstacle work is K candidates, independent of the obstacle count
    caps = [build_params(Scene.reference(m), LeaderPath([0], [0, 0, 8.0])).grid.capacity for m in (250, 750, 1500)]
    assert caps == sorted(caps) and caps[-1] <= 16


def test_far_outside_points_see_no_obstacle():
    scene = random_field(5, 200)
    params = build_params(scene, LeaderPath([0], scene.starts[0]))
    pts = jnp.asarray([[-1e5, 0, 0], [1e5, 1e5, 1e5], [0, 0, -1e4]], jnp.float32)
    sur = sense(pts, params.grid, params.centres, params.radii)
    assert not np.any(np.asarray(sur.obst_valid & (sur.obst_d2 < R * R)))
