"""The CPU sequential kernel against the JAX sequential update it stands in for
(:func:`jaxflock.sim.sequential.step_reference`, the definition): single steps
from random swarms in contact under every rule switch, whole rollouts, and
where it is used and where it is not."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflock
from jaxflock.native import sequential_kernel
from jaxflock.sim import dynamics, sequential, update
from jaxflock.task import approaches

pytestmark = pytest.mark.skipif(
    not sequential_kernel.available() and not os.environ.get("CI"), reason="no C++ compiler on this machine"
)
f32 = np.float32

RULES = [
    "paper",
    "update=sequential",
    "update=sequential,avoidance=obstacles",
    "update=sequential,removal=one-sided",
    "update=sequential,leader=exposed,avoidance=bodies",
    "contacts=boxes,update=sequential",
    "contacts=boxes,update=sequential,removal=one-sided,leader=exposed,avoidance=drones",
]


def params_for(rules, kernel, n_drones=30, obstacles=750):
    scene = jaxflock.Scene.reference(obstacles, n_drones=n_drones)
    return jaxflock.FlockEnv(scene, "test", rules=jaxflock.Rules.parse(rules), step_kernel=kernel).params


def swarm_in_contact(params, seed, n):
    """Members packed around an obstacle and the leader (some inside its box or sphere,
    some inside the obstacle, one on the floor, a few removed), headings random."""
    rng = np.random.default_rng(seed)
    centres, radii = np.asarray(params.centres)[:-1], np.asarray(params.radii)[:-1]
    k = rng.integers(0, len(centres))
    pos = centres[k] + rng.normal(size=(n, 3)) * (radii[k] + 1.5)
    pos[1] = pos[0] + np.array([0.2, 0.01, 0.0])  # in the leader's cone box and sphere
    pos[2] = pos[3] + np.array([0.05, 0.05, 0.0])  # two members touching
    pos[-1, 2] = 0.05  # on the floor
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    alive = rng.random(n) < 0.9
    alive[:4] = True
    return dynamics.make_state(
        params, pos.astype(f32), d.astype(f32), alive, f32(rng.uniform(0, 6)), f32(rng.uniform(-0.5, 0.5)), 100
    )


def steerings(params, state, seed):
    rng = np.random.default_rng(seed)
    n = state.pos.shape[0]
    weights = jnp.asarray(rng.uniform(0.0, 1.0, size=(n, 5)), jnp.float32)
    vectors = jnp.asarray(rng.uniform(-1.0, 1.0, size=(n, 3)), jnp.float32)
    return {
        "boids": approaches.Steering(approaches.BOIDS, params, jnp.asarray(jaxflock.BOIDS_OPTIONS[4], jnp.float32)),
        "weights": approaches.Steering(approaches.get("weights"), params, weights),
        "vector1": approaches.Steering(approaches.get("vector1"), params, vectors),
        "directions": update.Directions(vectors / jnp.linalg.norm(vectors, axis=-1, keepdims=True)),
    }


def one_step(params, state, steer):
    return jax.jit(lambda s: sequential.step(params, s, steer))(state)


CASES = [(rules, steer) for rules in RULES for steer in ("boids", "directions")] + [
    ("paper", "weights"),
    ("paper", "vector1"),
]


@pytest.mark.parametrize("rules, name", CASES)
def test_one_step_agrees_with_the_jax_loop_to_rounding(rules, name):
    kernel, reference = params_for(rules, True), params_for(rules, False)
    removed = 0
    for seed in range(4):
        state = swarm_in_contact(reference, seed, 30)
        (a, ka), (b, kb) = (one_step(p, state, steerings(p, state, seed)[name]) for p in (kernel, reference))
        np.testing.assert_array_equal(np.asarray(ka), np.asarray(kb), err_msg=f"{rules} {name} seed {seed}")
        for field in ("alive", "done", "removed_at", "removal_kind"):
            np.testing.assert_array_equal(np.asarray(getattr(a, field)), np.asarray(getattr(b, field)))
        np.testing.assert_allclose(np.asarray(a.pos), np.asarray(b.pos), rtol=0, atol=2e-6)
        np.testing.assert_allclose(np.asarray(a.dir), np.asarray(b.dir), rtol=0, atol=2e-6)
        np.testing.assert_allclose(np.asarray(a.principles), np.asarray(b.principles), rtol=0, atol=2e-5)
        removed += int(np.sum(np.asarray(kb) != 0))
    assert removed >= 4  # contacts were decided, not only free flight


def test_the_check_fails_when_the_kernel_breaks_a_rule():
    # the same comparison, against a reference whose removal rule differs: it must see the difference
    both = "contacts=boxes,removal=both,update=sequential,leader=exposed,avoidance=bodies"  # paper's, but both go
    kernel, other = params_for("paper", True), params_for(both, False)
    state = swarm_in_contact(other, 0, 30)
    steer = steerings(other, state, 0)["boids"]
    (_, ka), (_, kb) = one_step(kernel, state, steer), one_step(other, state, steer)
    assert not np.array_equal(np.asarray(ka), np.asarray(kb))


@pytest.mark.slow
@pytest.mark.parametrize("option", [1, 2, 3, 4])
def test_a_rollout_under_the_papers_rules_flies_like_the_jax_loop(option):
    """Boids through the reference field: the same alive drones for 150 steps, and
    positions a rounding apart for 75. A chaotic flock magnifies the rounding
    (measured: above 1e-5 from step 46-156, above 1e-3 from step 80-212, an alive
    flag apart from step 176-240), so longer runs are compared as distributions
    (docs/speed.md: step_kernel_agreement_paper.json)."""
    runs = []
    for kernel in (True, False):
        env = jaxflock.FlockEnv(jaxflock.Scene.reference(750), "test", rules=jaxflock.Rules.paper(), step_kernel=kernel)
        state = jax.jit(dynamics.reset)(env.params, 0)
        runs.append(env.rollout(jaxflock.BoidsPolicy.option(option), state=state, steps=150, record_positions=True))
    a, b = runs
    np.testing.assert_array_equal(a.metrics["alive_mask"], b.metrics["alive_mask"])
    np.testing.assert_array_equal(np.asarray(a.final_state.removed_at), np.asarray(b.final_state.removed_at))
    np.testing.assert_allclose(a.metrics["pos"][:75], b.metrics["pos"][:75], rtol=0, atol=1e-3)


def lowered(params, state, steer) -> str:
    return jax.jit(lambda s: sequential.step(params, s, steer)).lower(state).as_text()


def test_the_kernel_runs_only_when_asked_and_only_for_a_steering_it_knows():
    on, off = params_for("paper", True, n_drones=6, obstacles=0), params_for("paper", False, n_drones=6, obstacles=0)
    state = dynamics.reset(off)
    boids = approaches.Steering(approaches.BOIDS, off, jnp.asarray(jaxflock.BOIDS_OPTIONS[1], jnp.float32))
    assert sequential_kernel.TARGET in lowered(on, state, boids)
    assert sequential_kernel.TARGET not in lowered(off, state, boids)
    mine = lambda seen: seen.dir  # noqa: E731 (a user's steering: no kernel form, the JAX loop)
    assert sequential_kernel.TARGET not in lowered(on, state, mine)
    formation = approaches.get("formation")
    gains = jnp.ones((6, formation.action_size), jnp.float32)
    assert sequential_kernel.TARGET not in lowered(on, state, approaches.Steering(formation, on, gains))
    with jax.enable_x64(True):
        wide = params_for("paper", True, n_drones=6, obstacles=0)
        x64 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x, state)
        assert x64.pos.dtype == jnp.float64
        assert sequential_kernel.TARGET not in lowered(wide, x64, boids)  # float32 only
