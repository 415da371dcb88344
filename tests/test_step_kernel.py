"""The CPU step kernel (an XLA FFI custom call) against independent oracles: a
plain numpy loop in the stated order, the JAX reference, the hand-built
situations of the dynamics tests, and whole rollouts."""

import functools
import inspect
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflock
from jaxflock.native import mlp_kernel, step_kernel
from jaxflock.sim import dynamics
from jaxflock.sim.params import build_params
from jaxflock.task import approaches, policies

# CI machines have a compiler: there a missing kernel is a failure, not a skip
pytestmark = pytest.mark.skipif(
    not step_kernel.available() and not os.environ.get("CI"), reason="no C++ compiler on this machine"
)
f32 = np.float32


def numpy_oracle(params, pos, vel, alive, moving, avoidance="drones"):
    """Drone by drone, partners and candidates in increasing order, float32 throughout;
    with ``avoidance="drones"`` the surviving partners within R enter the avoidance sum
    after the obstacles (SPEC 3.3 as amended)."""
    grid = params.grid
    cells, origin, inv = np.asarray(grid.cells), np.asarray(grid.origin, f32), f32(grid.inv_cell)
    centres, radii = np.asarray(params.centres, f32), np.asarray(params.radii, f32)
    rd, r = f32(params.drone_radius), f32(params.perception_radius)
    pad = centres.shape[0] - 1
    n = pos.shape[0]

    def d2_of(a):
        return f32(f32(f32(a[0] * a[0]) + f32(a[1] * a[1])) + f32(a[2] * a[2]))

    obstacle = np.zeros(n, bool)
    avo = np.zeros((n, 3), f32)
    for i in range(n):
        ijk = np.floor((pos[i] - origin) * inv)
        ijk = np.clip(ijk, 0, np.asarray(grid.dims) - 1).astype(int)
        cell = (ijk[0] * grid.dims[1] + ijk[1]) * grid.dims[2] + ijk[2]
        for c in cells[cell]:
            rel = (pos[i] - centres[c]).astype(f32)
            d2 = d2_of(rel)
            reach = f32(radii[c] + rd)
            if c < pad and d2 < f32(reach * reach):
                obstacle[i] = True
            dist = f32(np.sqrt(d2)) if d2 > 0 else f32(0)
            if c < pad and 0 < dist < r:
                w = f32(f32(r - dist) / f32(r * dist))
                avo[i] = (avo[i] + (w * rel).astype(f32)).astype(f32)
    d2 = np.array([[d2_of((pos[j] - pos[i]).astype(f32)) for j in range(n)] for i in range(n)])
    two = f32(f32(2) * rd)
    drone = np.array(
        [
            i > 0 and moving[i] and any(j != i and moving[j] and d2[i, j] < f32(two * two) for j in range(n))
            for i in range(n)
        ]
    )
    floor = pos[:, 2] < rd
    kind = np.where(
        drone, dynamics.DRONE, np.where(obstacle, dynamics.OBSTACLE, np.where(floor, dynamics.FLOOR, dynamics.NONE))
    )
    kind = np.where(moving, kind, dynamics.NONE).astype(np.int8)
    surv = alive & (kind == dynamics.NONE)
    out = np.zeros((n, 5, 3), f32)
    for i in range(1, n):
        if not surv[i]:
            continue
        count, sd, sv = f32(0), np.zeros(3, f32), np.zeros(3, f32)
        for j in range(n):
            if j != i and surv[j] and d2[i, j] < f32(r * r):
                count = f32(count + 1)
                sd = (sd + (pos[j] - pos[i]).astype(f32)).astype(f32)
                sv = (sv + vel[j]).astype(f32)
        inv_c = f32(f32(1) / count) if count > 0 else f32(0)
        out[i, 0] = (sv * inv_c - vel[i]).astype(f32) if count > 0 else 0
        out[i, 1] = sd * inv_c
        out[i, 2] = -sd
        out[i, 3] = pos[0] - pos[i]
        a = avo[i]
        if avoidance == "drones":
            extra = np.zeros(3, f32)
            for j in range(n):
                dist = f32(np.sqrt(d2[i, j])) if d2[i, j] > 0 else f32(0)
                if j != i and surv[j] and 0 < dist < r:
                    w = f32(f32(r - dist) / f32(r * dist))
                    extra = (extra + (w * (pos[i] - pos[j]).astype(f32)).astype(f32)).astype(f32)
            a = (a + extra).astype(f32)
        norm = f32(np.sqrt(d2_of(a))) if d2_of(a) > 0 else f32(0)
        out[i, 4] = a / norm if norm >= f32(1e-12) else 0
    return kind, out


def scene_params(obstacles=750, envs=1):
    return jaxflock.FlockEnv(jaxflock.Scene.reference(obstacles), "test", num_envs=envs).params


def random_swarms(params, seed, e, n, spread=3.0):
    """Swarms around obstacle centres, so contacts, avoidance, the floor and drone
    contacts all occur; a member touching the leader in every swarm."""
    rng = np.random.default_rng(seed)
    centres = np.asarray(params.centres)[:-1]
    radii = np.asarray(params.radii)[:-1]
    k = rng.integers(0, len(centres), size=e)
    pos = centres[k][:, None, :] + rng.normal(size=(e, n, 3)) * spread
    touch = rng.random((e, n)) < 0.15  # some drones just inside an obstacle's skin
    direction = rng.normal(size=(e, n, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    pos = np.where(touch[..., None], centres[k][:, None, :] + direction * (radii[k][:, None, None] + 0.05), pos)
    pos[:, -1, 2] = 0.05  # one on the floor
    pos = pos.astype(f32)
    if n > 1:
        pos[:, 1] = pos[:, 0] + np.asarray([float(params.drone_radius), 0, 0], f32)
    vel = (rng.normal(size=(e, n, 3)) * 0.1).astype(f32)
    alive = rng.random((e, n)) < 0.9
    alive[:, :2] = True
    moving = alive & (rng.random((e, n)) < 0.95)
    moving[:, :2] = True
    return pos, vel, alive, moving


def one_swarm(p, pos, vel, alive, moving, avoidance="drones"):
    return step_kernel.member_terms(
        pos,
        vel,
        alive,
        moving,
        p.grid,
        p.centres,
        p.radii,
        p.drone_radius,
        p.perception_radius,
        reference=lambda: dynamics.member_terms_reference(p, pos, vel, alive, moving),
        avoidance=avoidance,
    )


def kernel_fn(params_axis=None, avoidance="drones"):
    one = lambda p, pos, vel, alive, moving: one_swarm(p, pos, vel, alive, moving, avoidance)  # noqa: E731
    return jax.jit(jax.vmap(one, in_axes=(params_axis, 0, 0, 0, 0)))


def reference_fn(params_axis=None):
    return jax.jit(jax.vmap(dynamics.member_terms_reference, in_axes=(params_axis, 0, 0, 0, 0)))


@pytest.mark.parametrize("avoidance", ["drones", "obstacles"])
@pytest.mark.parametrize("n", [2, 17, 30, 33])
def test_kernel_equals_a_plain_loop_bit_for_bit(n, avoidance):
    params = scene_params()
    pos, vel, alive, moving = random_swarms(params, n, 4, n)
    kind, principles = (np.asarray(x) for x in kernel_fn(avoidance=avoidance)(params, pos, vel, alive, moving))
    seen = set()
    for e in range(4):
        want_kind, want = numpy_oracle(params, pos[e], vel[e], alive[e], moving[e], avoidance)
        np.testing.assert_array_equal(kind[e], want_kind)
        np.testing.assert_array_equal(principles[e], want)
        seen |= set(want_kind.tolist())
    if n > 2:  # every kind of removal was exercised, and avoidance
        assert seen == {dynamics.NONE, dynamics.FLOOR, dynamics.OBSTACLE, dynamics.DRONE}
        assert np.abs(principles[:, :, 4]).sum() > 0
    assert (kind[:, 0] != dynamics.DRONE).all() and (kind[:, 1] == dynamics.DRONE).all()  # SPEC 3.8


def test_kernel_agrees_with_the_jax_reference():
    """Kinds exactly; the vectors to float rounding (XLA's fused sums take another order)."""
    params = scene_params()
    pos, vel, alive, moving = random_swarms(params, 9, 32, 30)
    got = [np.asarray(x) for x in kernel_fn()(params, pos, vel, alive, moving)]
    want = [np.asarray(x) for x in reference_fn()(params, pos, vel, alive, moving)]
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_allclose(got[1], want[1], rtol=1e-5, atol=1e-5)


def test_the_kernel_sees_the_drones_in_avoidance_only_when_the_rules_say_so():
    """The oracle's two modes differ on these swarms, so each bit-for-bit match above
    could not hold for the other mode: the flag is what the kernel computes."""
    params = scene_params()
    pos, vel, alive, moving = random_swarms(params, 3, 4, 30)
    with_drones = np.asarray(kernel_fn(avoidance="drones")(params, pos, vel, alive, moving)[1])
    without = np.asarray(kernel_fn(avoidance="obstacles")(params, pos, vel, alive, moving)[1])
    assert np.abs(with_drones[:, :, 4] - without[:, :, 4]).max() > 1e-3
    np.testing.assert_array_equal(with_drones[:, :, :4], without[:, :, :4])  # the other four are the same


def test_batched_kernel_equals_one_swarm_at_a_time_shared_or_own_fields():
    params = scene_params()
    pos, vel, alive, moving = random_swarms(params, 5, 6, 30)
    shared = kernel_fn()(params, pos, vel, alive, moving)
    # one parameter set per environment (random fields are stacked this way)
    stacked = jax.tree.map(lambda a: jnp.stack([a] * 6), params)
    own = kernel_fn(0)(stacked, pos, vel, alive, moving)
    # and a vmap of a vmap (environments x seeds)
    nested = jax.jit(jax.vmap(jax.vmap(one_swarm, in_axes=(None, 0, 0, 0, 0)), in_axes=(None, 0, 0, 0, 0)))(
        params, *(x.reshape((2, 3) + x.shape[1:]) for x in (pos, vel, alive, moving))
    )
    single = jax.jit(one_swarm)
    for e in (0, 3, 5):
        alone = single(params, pos[e], vel[e], alive[e], moving[e])
        for batch in (shared, own):
            for b, s in zip(batch, alone):
                np.testing.assert_array_equal(np.asarray(b[e]), np.asarray(s))
        for b, s in zip(nested, alone):
            np.testing.assert_array_equal(np.asarray(b[e // 3, e % 3]), np.asarray(s))


def test_the_hand_built_step_situations_hold_with_the_kernel(monkeypatch):
    """Every hand-computed case of tests/test_dynamics.py, stepped by the kernel."""
    import test_dynamics

    # the parameters setup() builds ask for the kernel
    monkeypatch.setattr(test_dynamics, "build_params", functools.partial(build_params, step_kernel=True))
    cases = [
        f
        for name, f in vars(test_dynamics).items()
        if name.startswith("test_") and callable(f) and not inspect.signature(f).parameters
    ]
    assert len(cases) >= 8
    for case in cases:
        case()
    params, state = test_dynamics.setup([[0, 0, 10], [0, 20, 10]], [test_dynamics.X] * 2)
    assert step_kernel.TARGET in test_dynamics.step.lower(params, state, state.dir).as_text()


def rollout(kernel_on, scene, steps=100, envs=None, rules=None):
    env = jaxflock.FlockEnv(scene, "test", num_envs=envs, step_kernel=kernel_on, rules=rules or jaxflock.Rules())
    return env.rollout(jaxflock.BoidsPolicy.option(4), steps=steps, state=env.reset(start_step=3000))


def random_fields():
    """Four random 1500-obstacle fields, the path not cleared: in 100 steps members
    hit obstacles and each other, and one leader hits an obstacle."""
    return [jaxflock.Scene.random(jax.random.PRNGKey(k), 1500) for k in range(4)]


@pytest.mark.parametrize("avoidance", ["drones", "obstacles"])
def test_a_rollout_with_the_kernel_flies_like_one_without(avoidance):
    """The same removals at the same steps and positions a rounding apart, for 100
    steps through four random fields (measured: 7.5e-5 apart at the end). A chaotic
    flock magnifies rounding later on (one removal differed at step 147), so longer
    horizons are compared statistically, not here. With obstacles-only avoidance
    members also hit each other; avoiding the drones, they do not here, and the
    normalised sum of many drone terms parts sooner (measured: 1.4e-5 apart at
    step 70, 0.13 at step 100 after a neighbour crossed R a step apart), so that
    mode is compared over 70 steps."""
    scenes = random_fields()
    rules = jaxflock.Rules(avoidance=avoidance)
    steps = 100 if avoidance == "obstacles" else 70
    with_kernel = rollout(True, scenes, steps=steps, rules=rules)
    without = rollout(False, scenes, steps=steps, rules=rules)
    for name in ("alive", "removed", "done"):
        np.testing.assert_array_equal(with_kernel.metrics[name], without.metrics[name])
    removed = np.asarray(with_kernel.metrics["removed"]).sum(axis=(0, 1))
    assert removed[dynamics.OBSTACLE] > 0
    if avoidance == "obstacles":  # a leader hits an obstacle before step 100
        assert removed[dynamics.DRONE] > 0 and with_kernel.metrics["done"][-1].any()
    np.testing.assert_allclose(np.asarray(with_kernel.final_state.pos), np.asarray(without.final_state.pos), atol=1e-3)
    np.testing.assert_allclose(with_kernel.metrics["leader_distance"], without.metrics["leader_distance"], atol=1e-4)


def test_the_kernel_is_in_the_compiled_step_only_when_asked():
    texts = {}
    for flag in (False, True):
        env = jaxflock.FlockEnv(jaxflock.Scene.reference(0), "test", num_envs=2, step_kernel=flag)
        state, key, policy = env.reset(), jax.random.PRNGKey(0), jaxflock.BoidsPolicy.option(4)
        texts[flag] = env._chunk_fn(2).lower(env.params, state, policy, key, 2).as_text()
    assert step_kernel.TARGET not in texts[False] and step_kernel.TARGET in texts[True]
    # the choice is a static field: one jitted function compiles both programs apart
    step = jax.jit(dynamics.step)
    for flag in (False, True, False):
        env = jaxflock.FlockEnv(jaxflock.Scene.reference(0), "test", step_kernel=flag)
        state = env.reset()
        assert (step_kernel.TARGET in step.lower(env.params, state, state.dir).as_text()) == flag


def test_the_kernel_is_off_unless_asked_for_and_no_environment_variable_turns_it_on(monkeypatch):
    monkeypatch.setenv("JAXFLOCK_STEP_KERNEL", "1")  # the variable earlier versions read: now without effect
    assert jaxflock.FlockEnv(jaxflock.Scene.reference(0), "test").params.step_kernel is False
    assert jaxflock.FlockEnv(jaxflock.Scene.reference(0), "test", step_kernel=True).params.step_kernel is True
    with pytest.raises(ValueError, match="step_kernel must be True or False, got 'yes'"):
        jaxflock.FlockEnv(jaxflock.Scene.reference(0), "test", step_kernel="yes")


def test_float64_positions_do_not_use_the_kernel():
    assert step_kernel.applies(np.zeros((3, 3), np.float32))
    assert not step_kernel.applies(np.zeros((3, 3), np.float64))


def test_a_missing_compiler_falls_back_to_the_jax_step(tmp_path):
    script = (
        "import jaxflock\n"
        "from jaxflock.native import step_kernel\n"
        "assert not step_kernel.available()\n"
        "env = jaxflock.FlockEnv(jaxflock.Scene.reference(750), 'test', num_envs=2, step_kernel=True)\n"
        "run = env.rollout(jaxflock.BoidsPolicy.option(4), steps=50, state=env.reset(start_step=3000))\n"
        "print(run.metrics['alive'][-1].tolist())\n"
    )
    env = dict(
        os.environ,
        CXX=str(tmp_path / "no-such-compiler"),
        XDG_CACHE_HOME=str(tmp_path / "cache"),
        TF_CPP_MIN_LOG_LEVEL="3",
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    expect = rollout(False, jaxflock.Scene.reference(750), steps=50, envs=2).metrics["alive"][-1].tolist()
    assert proc.stdout.strip() == str(expect)
    notes = [line for line in proc.stderr.splitlines() if "step kernel" in line]
    assert len(notes) == 1 and "using the JAX step" in notes[0]


# ----------------------------------------------------- movement vector I's observation
def nearest_pair(params_axis=None):
    def kernel(p, s):
        return step_kernel.nearest_features(
            s.pos,
            s.alive,
            p.grid,
            p.centres,
            p.radii,
            p.drone_radius,
            p.perception_radius,
            10,
            5,
            reference=lambda: approaches.nearest_features_reference(p, s),
        )

    return (
        jax.jit(jax.vmap(kernel, in_axes=(params_axis, 0))),
        jax.jit(jax.vmap(approaches.nearest_features_reference, in_axes=(params_axis, 0))),
    )


@pytest.mark.parametrize("start_step", [0, 3000])
def test_nearest_features_equal_the_jax_code_bit_for_bit(start_step):
    """Random fields, a fifth of the drones dead; at step 0 the start lattice has exact
    ties in distance, which both must break towards the lower index."""
    env = jaxflock.FlockEnv(random_fields(), "test")
    state = env.reset(start_step=start_step)
    alive = np.asarray(state.alive) & (np.random.default_rng(3).random(state.alive.shape) < 0.8)
    state = state.replace(alive=jnp.asarray(alive))
    kernel, reference = nearest_pair(0)
    got, want = kernel(env.params, state), reference(env.params, state)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    assert (np.asarray(got[0])[..., 0] > 0).sum() > 100
    if start_step:
        assert (np.asarray(got[1])[..., 0] > 0).sum() > 10  # obstacles within R were seen


def test_nearest_features_by_hand():
    """Member 1 with partners 1, 2 and 3 units away, one dead at 0.5, one beyond R;
    fewer drones than slots."""
    import test_dynamics

    pos = [[0, 0, 10], [20, 0, 10], [21, 0, 10], [20, 2, 10], [20, 0, 13], [20.5, 0, 10], [20, 0, 25]]
    params, state = test_dynamics.setup(
        pos, [test_dynamics.X] * 7, alive=np.array([True, True, True, True, True, False, True])
    )
    drones, obstacles = jax.jit(
        lambda p, s: step_kernel.nearest_features(
            s.pos,
            s.alive,
            p.grid,
            p.centres,
            p.radii,
            p.drone_radius,
            p.perception_radius,
            10,
            5,
            reference=lambda: approaches.nearest_features_reference(p, s),
        )
    )(params, state)
    want = np.zeros((10, 4), f32)
    want[:3] = [[1, 1, 0, 0], [2, 0, 1, 0], [3, 0, 0, 1]]
    np.testing.assert_allclose(np.asarray(drones)[1], want, atol=1e-6)
    assert not np.asarray(drones)[5].any()  # a dead drone sees nothing
    assert not np.asarray(obstacles).any()  # no obstacles in this scene


def test_vector1_observation_and_its_policy_use_the_kernels_only_when_asked():
    policy = jaxflock.load_policy("vector1_small")
    texts = {}
    for flag in (False, True):
        env = jaxflock.FlockEnv(jaxflock.Scene.reference(750), "test", num_envs=2, step_kernel=flag)
        texts[flag] = env._chunk_fn(2).lower(env.params, env.reset(), policy, jax.random.PRNGKey(0), 2).as_text()
    for target in (step_kernel.NEAREST_TARGET, mlp_kernel.INFER):
        assert target not in texts[False] and target in texts[True], target


@pytest.mark.parametrize("name", ["vector2_small", "weights_big", "yawpitch_combi"])
def test_a_trained_policy_by_the_kernel_steers_as_by_brax(name):
    """With the step kernel a trained network's inference runs in the SGD
    kernel's forward: the same directions to float32 rounding, mid-flight
    through 750 obstacles (the policy's own observations)."""
    policy = jaxflock.load_policy(name)
    env = jaxflock.FlockEnv(jaxflock.Scene.reference(750), "test", num_envs=3, step_kernel=True)
    state = env.reset(start_step=3000)
    key = jax.random.PRNGKey(0)
    step = jax.jit(jax.vmap(policies.member_directions, in_axes=(None, None, 0, None)))
    by_kernel = step(policy, env.params, state, key)
    by_brax = step(policy, env.params.replace(step_kernel=False), state, key)
    assert mlp_kernel.INFER in step.lower(policy, env.params, state, key).as_text()
    assert mlp_kernel.INFER not in step.lower(policy, env.params.replace(step_kernel=False), state, key).as_text()
    np.testing.assert_allclose(np.asarray(by_kernel), np.asarray(by_brax), atol=2e-5)


def test_several_devices_use_the_jax_step_with_one_line():
    """With a mesh XLA would gather every environment onto each device for the custom call."""
    script = (
        "import jax, jaxflock\n"
        "from jaxflock.native import step_kernel\n"
        "env = jaxflock.FlockEnv(jaxflock.Scene.reference(0), 'test', num_envs=2, step_kernel=True)\n"
        "state = env.reset()\n"
        "text = env._chunk_fn(2).lower(env.params, state, jaxflock.BoidsPolicy.option(4), jax.random.PRNGKey(0), 2)"
        ".as_text()\n"
        "print(jax.device_count(), step_kernel.TARGET in text)\n"
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["2", "False"]
    notes = [line for line in proc.stderr.splitlines() if "step kernel" in line]
    assert len(notes) == 1 and "one device" in notes[0]


def test_the_kernels_build_with_warnings_as_errors(tmp_path):
    from jaxflock.native import build

    source = tmp_path / "warns.cc"
    source.write_text('extern "C" int f(int x) { int unused = 1; return x; }\n')
    with pytest.raises(RuntimeError, match="warnings being treated as errors"):
        build._build(str(source), build.COMMON_FLAGS, str(tmp_path / "warns.so"))
    relaxed = tuple(f for f in build.COMMON_FLAGS if f != "-Werror")  # the same source builds without the flag
    build._build(str(source), relaxed, str(tmp_path / "warns.so"))
    assert (tmp_path / "warns.so").exists()
