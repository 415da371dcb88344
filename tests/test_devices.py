"""Training sharded over two (forced host) devices equals one device."""

import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.slow

SCRIPT = textwrap.dedent("""
    import dataclasses, json, sys
    import jax, numpy as np
    from jaxflock.learning.loop import device_mesh, fit, init_state
    from jaxflock.learning.ppo import PPOConfig, build_env_params, make_train
    assert len(jax.devices()) == 2, jax.devices()
    cfg = PPOConfig(approach="vector2", num_envs=8, batch_size=8, num_minibatches=2, unroll_length=10,
                    episode_length=200, policy_hidden_layer_sizes=(16, 16), value_hidden_layer_sizes=(16, 16))
    cfg = dataclasses.replace(cfg, num_timesteps=cfg.drone_steps_per_iteration * 3)
    out = {}
    for name, devices in (("one", jax.devices()[:1]), ("two", jax.devices())):
        train, mesh = make_train(cfg), device_mesh(devices)
        params = build_env_params(cfg)
        state = fit(train, init_state(train, jax.random.PRNGKey(cfg.seed), params, mesh), params, chunk=3, mesh=mesh)
        out[name + "_devices"] = sorted(str(d) for d in state.env_state.swarm.pos.sharding.device_set)
        out[name] = [np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(state.params)]
        out[name + "_pos"] = np.asarray(state.env_state.swarm.pos).tolist()
    json.dump(out, sys.stdout)
""")


def test_two_devices_match_one_device():
    import json

    import numpy as np

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(out["one_devices"]) == 1 and len(out["two_devices"]) == 2  # really sharded over two
    for a, b in zip(out["one"], out["two"]):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["one_pos"]), np.asarray(out["two_pos"]), atol=1e-3)
