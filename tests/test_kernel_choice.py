"""The CPU kernels are an explicit, recorded and GPU-safe choice: every custom call
is guarded by the platform (a program lowered for CUDA holds none), the choice
is written into every output, and a resume with another choice is refused."""

import dataclasses
import functools
import json
import os

import jax
import pytest
from jax import export

import jaxflock
from jaxflock import cli
from jaxflock.learning.network_policy import NetworkPolicy
from jaxflock.learning.ppo import PPOConfig, build_env_params, make_train
from jaxflock.native import mlp_kernel, step_kernel

TARGETS = (step_kernel.TARGET, step_kernel.NEAREST_TARGET, mlp_kernel.FORWARD, mlp_kernel.INFER, mlp_kernel.BACKWARD)
TINY = dict(
    approach="vector1",
    num_envs=2,
    batch_size=2,
    num_minibatches=2,
    unroll_length=4,
    episode_length=50,
    policy_hidden_layer_sizes=(16, 16),
    value_hidden_layer_sizes=(16, 16),
    num_timesteps=1,
)


def kernels_built():
    if not (step_kernel.available() and mlp_kernel.available()):
        if os.environ.get("CI"):
            pytest.fail("CI has a C++ compiler: the kernels must build there")
        pytest.skip("no C++ compiler on this machine")


def ppo_iteration():
    cfg = PPOConfig(**TINY, sgd_kernel=True, step_kernel=True)
    trainer = make_train(cfg)
    params = build_env_params(cfg)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0), params)
    return jax.jit(functools.partial(trainer.iterations, n=1)), (state, params)


def policy_step():
    """One FlockEnv step of a trained vector I network with the step kernel (its
    inference then runs in the SGD kernel's forward too)."""
    env = jaxflock.FlockEnv(jaxflock.Scene.reference(750), "test", num_envs=2, step_kernel=True)
    policy = jaxflock.load_policy("vector1_small")
    state = env.reset()
    return jax.jit(env._policy_step_fn()), (env.params, state, policy, jax.random.split(jax.random.PRNGKey(0), 2))


@pytest.mark.parametrize("program", [ppo_iteration, policy_step], ids=["ppo_iteration", "policy_step"])
def test_no_custom_call_reaches_a_cuda_program(program):
    kernels_built()
    fn, args = program()
    cpu = fn.lower(*args).as_text()
    # the check can fail: on the CPU these programs do hold the kernels' calls
    present = [t for t in TARGETS if t in cpu]
    assert step_kernel.TARGET in present and mlp_kernel.INFER in present, present
    cuda = export.export(fn, platforms=["cuda"])(*args).mlir_module()
    assert "jaxflock_" not in cuda
    assert not [t for t in TARGETS if t in cuda]


def test_sgd_kernel_calls_are_guarded_by_the_platform():
    """mlp_kernel's calls sit behind lax.platform_dependent like the step kernel's."""
    kernels_built()
    fn, args = ppo_iteration()
    cuda = export.export(fn, platforms=["cuda"])(*args).mlir_module()
    assert mlp_kernel.FORWARD not in cuda and mlp_kernel.BACKWARD not in cuda


# ------------------------------------------------------------------ recorded
def run_cli(*argv):
    return cli.main([str(a) for a in argv])


def test_simulate_and_evaluate_record_the_step_kernel(tmp_path, capsys):
    for flag, out in ((False, tmp_path / "off"), (True, tmp_path / "on")):
        extra = ["--step-kernel"] if flag else []
        assert (
            run_cli("simulate", "--obstacles", 0, "--steps", 20, "--quiet", "--no-plots", "--out", out / "sim", *extra)
            == 0
        )
        assert json.loads((out / "sim" / "summary.json").read_text())["step_kernel"] is flag
        assert (
            run_cli(
                "evaluate",
                "boids:4",
                "--scenes",
                2,
                "--steps",
                20,
                "--obstacles",
                0,
                "--quiet",
                "--no-plots",
                "--out",
                out / "ev",
                *extra,
            )
            == 0
        )
        assert json.loads((out / "ev" / "evaluation.json").read_text())["step_kernel"] is flag
    capsys.readouterr()


@pytest.mark.slow  # minutes: the full suite's, not the fast lane's
def test_train_records_the_kernels_and_refuses_to_resume_with_others(tmp_path, capsys):
    out = tmp_path / "run"
    base = [
        "train",
        "--approach",
        "vector2",
        "--set",
        "small",
        "--envs",
        "8",
        "--batch-size",
        "8",
        "--num-minibatches",
        "2",
        "--unroll-length",
        "10",
        "--episode-length",
        "100",
        "--hidden",
        "16,16",
        "--quiet",
        "--out",
        out,
    ]
    assert run_cli(*base, "--steps", 2 * 8 * 2 * 10 * 29, "--step-kernel", "--checkpoint-every", 1) == 0
    saved = json.loads((out / "config.json").read_text())
    assert saved["step_kernel"] is True and "sgd_kernel" not in saved  # off: at its default
    capsys.readouterr()
    assert run_cli(*base, "--steps", 4 * 8 * 2 * 10 * 29, "--resume") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot resume" in err[0] and "step_kernel was True, now False" in err[0], err
    assert run_cli(*base, "--steps", 4 * 8 * 2 * 10 * 29, "--resume", "--step-kernel", "--sgd-kernel") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sgd_kernel was False, now True" in err[0], err
    assert run_cli(*base, "--steps", 4 * 8 * 2 * 10 * 29, "--resume", "--step-kernel") == 0
    capsys.readouterr()


def test_the_kernel_setting_is_a_config_field_with_a_typed_check():
    assert PPOConfig().step_kernel is False
    on = PPOConfig(step_kernel=True)
    assert on.to_json()["step_kernel"] is True and PPOConfig.from_json(on.to_json()) == on
    with pytest.raises(ValueError, match="step_kernel must be true or false, got 1"):
        PPOConfig(step_kernel=1)
    cfg = PPOConfig(**TINY, step_kernel=True)
    assert build_env_params(cfg).step_kernel is True
    assert build_env_params(dataclasses.replace(cfg, step_kernel=False)).step_kernel is False


def test_network_policies_of_other_activations_never_run_in_the_kernel():
    """The kernel computes SiLU networks; a tanh network keeps brax's apply."""
    kernels_built()
    from brax.training.acme import running_statistics, specs

    from jaxflock.learning.networks import MLPNetworks, make_networks

    spec = jaxflock.task.approaches.get("vector2")
    net = MLPNetworks((16, 16), (16, 16), activation="tanh")
    nets = make_networks(spec, net)
    policy = NetworkPolicy(
        running_statistics.init_state(specs.Array((spec.obs_size,), jax.numpy.float32)),
        nets.policy_network.init(jax.random.PRNGKey(0)),
        approach=spec,
        network=net,
        kernel=True,
    )
    obs = jax.numpy.zeros((30, spec.obs_size))
    text = jax.jit(policy.act).lower(obs, jax.random.PRNGKey(0)).as_text()
    assert mlp_kernel.INFER not in text
    silu = policy.replace(network=MLPNetworks((16, 16), (16, 16)))
    assert mlp_kernel.INFER in jax.jit(silu.act).lower(obs, jax.random.PRNGKey(0)).as_text()
