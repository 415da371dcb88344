"""Large-swarm neighbour lists against brute force and against all pairs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import brute_principles

import jaxflock
from jaxflock.sim import dynamics, neighbours
from jaxflock.sim.scene import Scene
from jaxflock.task.env import NeighbourOverflowError
from jaxflock.task.policies import member_directions


def brute_pairs(pos, alive, cutoff):
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    ok = alive[:, None] & alive[None, :] & ~np.eye(len(pos), dtype=bool) & (d < cutoff)
    return [set(np.flatnonzero(row).tolist()) for row in ok]


@pytest.mark.parametrize("n,spread,seed", [(50, 8.0, 0), (300, 30.0, 1), (300, 6.0, 2), (2000, 80.0, 3)])
def test_list_holds_exactly_the_pairs_within_cutoff(n, spread, seed):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-spread, spread, size=(n, 3)) + [500.0, 0, 20]  # away from the origin, like a flight
    alive = rng.random(n) < 0.9
    spec = neighbours.ListSpec.for_swarm(n, 5.0, 0.1, capacity=n, budget=n)
    nl = jax.jit(neighbours.build_list, static_argnums=2)(jnp.asarray(pos, jnp.float32), jnp.asarray(alive), spec, 0)
    p32 = np.asarray(jnp.asarray(pos, jnp.float32), float)
    want = brute_pairs(p32, alive, spec.cutoff)
    partner = np.asarray(nl.partner)
    for i in range(n):
        got = set(int(j) for j in partner[i] if j < n)
        d = np.linalg.norm(p32[list(got ^ want[i])] - p32[i], axis=-1) if got ^ want[i] else []
        assert got == want[i] or np.all(np.abs(np.asarray(d) - spec.cutoff) < 1e-4), i
    assert not bool(nl.overflow)
    assert int(nl.max_count) == max(len(w) for w in want)


def test_overflow_is_flagged_not_silent():
    rng = np.random.default_rng(5)
    pos = jnp.asarray(rng.uniform(-3, 3, size=(200, 3)), jnp.float32)
    spec = neighbours.ListSpec.for_swarm(200, 5.0, 0.1, capacity=8, budget=300)
    nl = neighbours.build_list(pos, jnp.ones(200, bool), spec, 0)
    assert bool(nl.overflow) and int(nl.max_count) > 8
    spec = neighbours.ListSpec.for_swarm(200, 5.0, 0.1, capacity=256, budget=16)
    nl = neighbours.build_list(pos, jnp.ones(200, bool), spec, 0)
    assert bool(nl.overflow) and int(nl.max_candidates) > 16


def test_list_mode_principles_match_brute_force():
    scene = Scene.large_swarm(400, 750)
    env = jaxflock.FlockEnv(scene, "test", neighbour_list=True)
    state = env.reset(start_step=2000)
    pos = np.asarray(state.pos, float)
    dirs = np.asarray(state.dir, float)
    alive = np.asarray(state.alive)
    m = int(env.params.n_obstacles)
    expect = brute_principles(pos, dirs, alive, 0.1, 5.0, np.asarray(env.params.centres[:m], float))
    np.testing.assert_allclose(np.asarray(state.principles), expect, atol=2e-5)


def test_list_mode_steps_equal_all_pairs_steps():
    # 300 drones packed into the paper's start box: crowded, so drones collide;
    # 40 steps span 8 list rebuilds
    scene = Scene.reference(750, n_drones=300)
    dense = jaxflock.FlockEnv(scene, "test", neighbour_list=False)
    listed = jaxflock.FlockEnv(scene, "test", neighbour_list=True)
    assert dense.params.list_spec is None and listed.params.list_spec is not None
    # raw steps do not resize (rollout does): room for every drone, so the list cannot overflow
    listed.params = listed.params.replace(
        list_spec=dataclasses.replace(listed.params.list_spec, capacity=300, budget=300)
    )
    policy = jaxflock.BoidsPolicy.option(4)
    step = lambda env: jax.jit(lambda s: dynamics.step(env.params, s, member_directions(policy, env.params, s, None)))  # noqa: E731
    sl = listed.reset()
    fd, fl = step(dense), step(listed)
    removed = 0
    for t in range(40):
        # the all-pairs step from the list path's own snapshot: one step of difference at most
        sd, kd = fd(sl.replace(neighbours=None))
        sl, kl = fl(sl)
        np.testing.assert_array_equal(np.asarray(kd), np.asarray(kl), err_msg=f"step {t}")
        np.testing.assert_allclose(np.asarray(sl.pos), np.asarray(sd.pos), atol=1e-5)
        # partners are summed in another order than all pairs: equal to float32 rounding
        np.testing.assert_allclose(np.asarray(sl.principles), np.asarray(sd.principles), atol=1e-4, rtol=1e-5)
        removed += int(np.sum(np.asarray(kd) > 0))
    assert not bool(sl.neighbours.overflow)
    assert int(sl.t) - int(sl.neighbours.built_at) < 5 and removed > 0


def test_rollout_grows_an_overflowing_list_and_reruns(capsys):
    scene = Scene.large_swarm(300, 0)
    small = jaxflock.FlockEnv(scene, "test", neighbour_list=True)
    small.params = small.params.replace(list_spec=dataclasses.replace(small.params.list_spec, capacity=4))
    big = jaxflock.FlockEnv(scene, "test", neighbour_list=True)
    big.params = big.params.replace(list_spec=dataclasses.replace(big.params.list_spec, capacity=128))
    policy = jaxflock.BoidsPolicy.option(4)
    state = small.refresh_neighbours(small.reset())
    with pytest.raises(NeighbourOverflowError, match="capacity 4"):
        small.check(
            jax.jit(lambda s: dynamics.step(small.params, s, member_directions(policy, small.params, s, None))[0])(
                state
            )
        )
    a = small.rollout(policy, steps=60, chunk=30)
    assert "resized" in capsys.readouterr().err
    assert small.params.list_spec.capacity > 4 and not small.neighbour_overflow(a.final_state)
    b = big.rollout(policy, steps=60, chunk=30)
    np.testing.assert_array_equal(a.metrics["alive"], b.metrics["alive"])
    np.testing.assert_allclose(np.asarray(a.final_state.pos), np.asarray(b.final_state.pos), atol=1e-4)


def test_large_swarm_scene_keeps_the_papers_density():
    for n in (30, 1000, 4096):
        s = Scene.large_swarm(n, 0)
        (x0, x1), (y0, y1), (z0, z1) = s.world.start_box
        assert (x1 - x0) * (y1 - y0) * (z1 - z0) / n == pytest.approx(2000 / 30)
    np.testing.assert_array_equal(Scene.large_swarm(30, 0).starts, Scene.reference(0).starts)
