"""The CPU pair kernel (an XLA FFI custom call) against independent oracles: a
plain numpy loop summing in order, the JAX reference, and whole rollouts."""

import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import jaxflock
from jaxflock import neighbours, pair_kernel

# CI machines have a compiler: there a missing kernel is a failure, not a skip
pytestmark = pytest.mark.skipif(not pair_kernel.available() and not os.environ.get("CI"),
                                reason="no C++ compiler on this machine")
C2, P2 = np.float32(1.0) * np.float32(1.0), np.float32(10.0) * np.float32(10.0)


def numpy_oracle(p, v, alive, moving, other, c2=C2, p2=P2):
    """Pair by pair, partners in increasing order, float32 throughout."""
    n = p.shape[0]
    d2 = np.zeros((n, n), np.float32)
    for i in range(n):
        for j in range(n):
            d = (p[j] - p[i]).astype(np.float32)
            d2[i, j] = np.float32(np.float32(d[0] * d[0]) + np.float32(d[1] * d[1])) + np.float32(d[2] * d[2])
    drone = np.array([i > 0 and any(j != i and moving[i] and moving[j] and d2[i, j] < c2 for j in range(n))
                      for i in range(n)])
    surv = alive & ~(moving & (drone | other))
    count = np.zeros(n, np.float32)
    sd = np.zeros((n, 3), np.float32)
    sv = np.zeros((n, 3), np.float32)
    for i in range(n):
        for j in range(n):
            if j != i and surv[i] and surv[j] and d2[i, j] < p2:
                count[i] += np.float32(1)
                sd[i] = (sd[i] + (p[j] - p[i]).astype(np.float32)).astype(np.float32)
                sv[i] = (sv[i] + v[j]).astype(np.float32)
    return drone, count, sd, sv


def random_swarms(seed, e, n, spread=4.0):
    rng = np.random.default_rng(seed)
    pos = (rng.normal(size=(e, n, 3)) * spread).astype(np.float32)
    pos[:, 1] = pos[:, 0] + 0.3  # a member touching the leader: removed, the leader stays
    vel = (rng.normal(size=(e, n, 3)) * 0.1).astype(np.float32)
    alive = rng.random((e, n)) < 0.9
    moving = alive & (rng.random((e, n)) < 0.95)
    other = rng.random((e, n)) < 0.05
    return pos, vel, alive, moving, other


def kernel(pos, vel, alive, moving, other):
    def one(p, v, a, m, o):
        diff, d2 = neighbours.pairwise(p)
        return pair_kernel.pair_terms(p, diff, d2, v, a, m, o, C2, P2)

    fn = jax.jit(jax.vmap(one)) if pos.ndim == 3 else jax.jit(one)
    return [np.asarray(x) for x in fn(pos, vel, alive, moving, other)]


@pytest.mark.parametrize("n", [2, 17, 30, 33])
def test_kernel_equals_a_plain_loop_bit_for_bit(n):
    pos, vel, alive, moving, other = random_swarms(n, 3, n)
    out = kernel(pos, vel, alive, moving, other)
    for e in range(3):
        expect = numpy_oracle(pos[e], vel[e], alive[e], moving[e], other[e])
        for got, want in zip(out, expect):
            np.testing.assert_array_equal(got[e], want)
    assert not out[0][:, 0].any() and out[0][:, 1].any()  # the leader is never removed by a member


def test_batched_kernel_equals_one_swarm_at_a_time():
    pos, vel, alive, moving, other = random_swarms(5, 64, 30)
    batched = kernel(pos, vel, alive, moving, other)
    for e in (0, 17, 63):
        single = kernel(pos[e], vel[e], alive[e], moving[e], other[e])
        for b, s in zip(batched, single):
            np.testing.assert_array_equal(b[e], s)


def test_kernel_agrees_with_the_jax_reference():
    """Flags and counts exactly; sums to float rounding (XLA's fused sum is not in partner order)."""
    pos, vel, alive, moving, other = random_swarms(9, 32, 30)

    def ref(p, v, a, m, o):
        diff, d2 = neighbours.pairwise(p)
        return pair_kernel.pair_terms_reference(diff, d2, v, a, m, o, C2, P2)

    want = [np.asarray(x) for x in jax.jit(jax.vmap(ref))(pos, vel, alive, moving, other)]
    got = kernel(pos, vel, alive, moving, other)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
    for g, w in zip(got[2:], want[2:]):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-5)


def rollout(monkeypatch, kernel_on, steps=150, envs=4):
    monkeypatch.setenv("JAXFLOCK_PAIR_KERNEL", "1" if kernel_on else "0")
    env = jaxflock.FlockEnv(jaxflock.Scene.reference(750), "test", num_envs=envs)
    return env.rollout(jaxflock.BoidsPolicy.option(4), steps=steps, state=env.reset(start_step=3000))


def test_a_rollout_with_the_kernel_flies_like_one_without(monkeypatch):
    with_kernel = rollout(monkeypatch, True)
    without = rollout(monkeypatch, False)
    for name in ("alive", "removed", "done"):
        np.testing.assert_array_equal(with_kernel.metrics[name], without.metrics[name])
    np.testing.assert_allclose(np.asarray(with_kernel.final_state.pos), np.asarray(without.final_state.pos), atol=1e-3)
    np.testing.assert_allclose(with_kernel.metrics["leader_distance"], without.metrics["leader_distance"], atol=1e-3)


def test_the_kernel_is_in_the_compiled_step_only_when_asked(monkeypatch):
    env = jaxflock.FlockEnv(jaxflock.Scene.reference(0), "test", num_envs=2)
    state, key, policy = env.reset(), jax.random.PRNGKey(0), jaxflock.BoidsPolicy.option(4)
    texts = {}
    for flag in ("0", "1"):
        monkeypatch.setenv("JAXFLOCK_PAIR_KERNEL", flag)
        texts[flag] = env._chunk_fn(2).lower(env.params, state, policy, key, 2).as_text()
    assert pair_kernel.TARGET not in texts["0"] and pair_kernel.TARGET in texts["1"]


def test_float64_positions_do_not_use_the_kernel(monkeypatch):
    monkeypatch.setenv("JAXFLOCK_PAIR_KERNEL", "1")
    assert pair_kernel.enabled(np.zeros((3, 3), np.float32))
    assert not pair_kernel.enabled(np.zeros((3, 3), np.float64))


def test_a_missing_compiler_falls_back_to_the_jax_step(tmp_path, monkeypatch):
    script = (
        "import jaxflock\n"
        "from jaxflock import pair_kernel\n"
        "assert not pair_kernel.available()\n"
        "env = jaxflock.FlockEnv(jaxflock.Scene.reference(750), 'test', num_envs=2)\n"
        "run = env.rollout(jaxflock.BoidsPolicy.option(4), steps=50, state=env.reset(start_step=3000))\n"
        "print(run.metrics['alive'][-1].tolist())\n")
    env = dict(os.environ, JAXFLOCK_PAIR_KERNEL="1", CXX=str(tmp_path / "no-such-compiler"),
               XDG_CACHE_HOME=str(tmp_path / "cache"), TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    expect = rollout(monkeypatch, False, steps=50, envs=2).metrics["alive"][-1].tolist()
    assert proc.stdout.strip() == str(expect)
    notes = [line for line in proc.stderr.splitlines() if "pair kernel" in line]
    assert len(notes) == 1 and "using the JAX step" in notes[0]
