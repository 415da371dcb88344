"""The researcher's front door: ``jaxflock.learning``'s names, ``progress_fn``
and TensorBoard, ``--import`` on the command line, and a user's run that
reloads from its record alone."""

import dataclasses
import glob
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import jaxflock
from jaxflock.learning import MLPNetworks, PPOConfig, train
from jaxflock.task import approaches

ENV = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
TINY = dict(
    training_set="small", num_envs=4, batch_size=4, num_minibatches=2, unroll_length=5, episode_length=100, n_drones=6
)
TINY_FLAGS = [
    "--set",
    "small",
    "--envs",
    "4",
    "--batch-size",
    "4",
    "--num-minibatches",
    "2",
    "--unroll-length",
    "5",
    "--episode-length",
    "100",
    "--hidden",
    "8,8",
]
PER_ITERATION = 2 * 5 * 4 * 5  # unrolls x unroll length x envs x members (6 drones)

USER_FILE = """
import dataclasses
import jaxflock
from jaxflock.task import approaches

jaxflock.register_approach(dataclasses.replace(approaches.VECTOR2, name="{name}", description="a user's copy"))
"""


def _console(*argv, cwd=None, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "jaxflock", *map(str, argv)],
        capture_output=True,
        text=True,
        env=ENV,
        cwd=cwd,
        timeout=timeout,
    )


def _one_line(proc, needle):
    lines = [line for line in proc.stderr.strip().splitlines() if line.strip()]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and lines[-1].startswith("jaxflock: error:"), proc.stderr
    assert needle in lines[-1], proc.stderr


def test_the_learning_package_is_a_front_door():
    from jaxflock.learning import config, networks, run

    assert PPOConfig is config.PPOConfig and MLPNetworks is networks.MLPNetworks and train is run.train
    with pytest.raises(AttributeError):
        jaxflock.learning.no_such_name  # noqa: B018


def test_approach_returns_the_registered_value_and_is_keyword_only():
    assert jaxflock.approach("vector1") is approaches.VECTOR1
    with pytest.raises(ValueError, match="unknown approach 'nope'"):
        jaxflock.approach("nope")
    with pytest.raises(ValueError, match="registered name"):
        jaxflock.approach(approaches.VECTOR1)
    with pytest.raises(TypeError):  # 3, -1.0, 1.0 side by side is refused
        approaches.Approach("x", "d", (), 3, -1.0, 1.0, approaches.VECTOR2.observe, approaches.VECTOR2.steer)


def test_progress_fn_sees_every_iteration_in_order_with_the_csv_rows(tmp_path):
    seen = []
    cfg = PPOConfig(approach="vector2", num_timesteps=3 * PER_ITERATION, **TINY)
    out = str(tmp_path / "run")
    train(cfg, out, quiet=True, checkpoint_every=2, progress_fn=lambda step, m: seen.append((step, dict(m))))
    assert [s for s, _ in seen] == [PER_ITERATION, 2 * PER_ITERATION, 3 * PER_ITERATION]
    assert [m["iteration"] for _, m in seen] == [1, 2, 3]
    rows = np.genfromtxt(os.path.join(out, "metrics.csv"), delimiter=",", names=True)
    np.testing.assert_allclose([m["mean_reward"] for _, m in seen], rows["mean_reward"], rtol=1e-6)


def test_progress_fn_must_be_callable(tmp_path):
    cfg = PPOConfig(approach="vector2", num_timesteps=PER_ITERATION, **TINY)
    with pytest.raises(ValueError, match="progress_fn must be a callable"):
        train(cfg, str(tmp_path / "run"), quiet=True, progress_fn="print")
    assert not os.path.exists(tmp_path / "run")


def test_tensorboard_writes_the_iterations_as_event_files(tmp_path):
    import struct

    from tensorboardX.proto.event_pb2 import Event

    board = tmp_path / "tb"
    cfg = PPOConfig(approach="vector2", num_timesteps=2 * PER_ITERATION, **TINY)
    train(cfg, str(tmp_path / "run"), quiet=True, tensorboard=str(board))
    files = glob.glob(str(board / "events.out.tfevents.*"))
    assert len(files) == 1
    steps, data = {}, open(files[0], "rb").read()
    at = 0
    while at < len(data):  # TFRecord framing: u64 length, u32 crc, payload, u32 crc
        (length,) = struct.unpack("<Q", data[at : at + 8])
        event = Event.FromString(data[at + 12 : at + 12 + length])
        at += 12 + length + 4
        for value in event.summary.value:
            steps.setdefault(value.tag, []).append(event.step)
    assert steps["mean_reward"] == [PER_ITERATION, 2 * PER_ITERATION]


def test_an_mlp_networks_run_reloads_from_its_record_alone(tmp_path):
    net = MLPNetworks((8, 8), (16, 16))
    cfg = PPOConfig(approach="vector2", num_timesteps=PER_ITERATION, network_factory=net, **TINY)
    assert (cfg.policy_hidden_layer_sizes, cfg.value_hidden_layer_sizes) == ((8, 8), (16, 16))
    out = str(tmp_path / "run")
    train(cfg, out, quiet=True)
    policy = jaxflock.load_policy(out)
    assert policy.policy_hidden == (8, 8) and policy.value_hidden == (16, 16)
    assert jaxflock.load_policy(out, network_factory=net).policy_hidden == (8, 8)  # the same value: accepted
    with pytest.raises(ValueError, match="is another network"):
        jaxflock.load_policy(out, network_factory=MLPNetworks((8, 8), (16, 16), activation="relu"))


def test_a_relu_run_records_its_activation_and_refuses_silu(tmp_path):
    relu = MLPNetworks((8, 8), (8, 8), activation="relu")
    cfg = PPOConfig(approach="vector2", num_timesteps=PER_ITERATION, network_factory=relu, **TINY)
    assert cfg.to_json()["network"] == "mlp:relu:gaussian"
    out = str(tmp_path / "run")
    train(cfg, out, quiet=True)
    jaxflock.load_policy(out)  # rebuilt as relu from the record
    with pytest.raises(ValueError, match="is another network"):
        jaxflock.load_policy(out, network_factory=MLPNetworks((8, 8), (8, 8)))


def test_a_shipped_model_refuses_another_network_of_the_same_sizes():
    with pytest.raises(ValueError, match="is another network"):
        jaxflock.load_policy("vector1_small", network_factory=MLPNetworks((64, 64), (64, 64), activation="relu"))


def test_mlp_sizes_that_contradict_the_fields_are_refused():
    with pytest.raises(ValueError, match="give one of them"):
        PPOConfig(approach="vector2", network_factory=MLPNetworks((8, 8), (8, 8)), policy_hidden_layer_sizes=(32,))


def test_import_gives_a_user_approach_a_command_line_handle(tmp_path):
    name = "users_copy"
    user = tmp_path / "mine.py"
    user.write_text(USER_FILE.format(name=name))
    out = tmp_path / "run"
    proc = _console(
        "train", "--import", user, "--approach", name, *TINY_FLAGS, "--steps", 2 * 5 * 4 * 29, "--out", out, "--quiet"
    )
    assert proc.returncode == 0, proc.stderr
    proc = _console(
        "evaluate", "--import", user, out, "--scenes", 1, "--steps", 30, "--out", tmp_path / "ev", "--quiet"
    )
    assert proc.returncode == 0, proc.stderr
    assert name in proc.stdout or str(out) in proc.stdout
    proc = _console(
        "simulate", "--import", user, "--policy", out, "--steps", 20, "--quiet", "--no-plots", "--out", tmp_path / "s"
    )
    assert proc.returncode == 0, proc.stderr
    # without the import the run's approach is unknown: one line that says what to pass
    refused = _console("evaluate", out, "--scenes", 1, "--steps", 30, "--out", tmp_path / "ev2", "--quiet")
    _one_line(refused, "--import")


@pytest.mark.slow
def test_import_replay_flies_a_user_run_in_pybullet(tmp_path):
    name = "users_copy_replay"
    user = tmp_path / "mine.py"
    user.write_text(USER_FILE.format(name=name))
    out = tmp_path / "run"
    proc = _console(
        "train", "--import", user, "--approach", name, *TINY_FLAGS, "--steps", 2 * 5 * 4 * 29, "--out", out, "--quiet"
    )
    assert proc.returncode == 0, proc.stderr
    proc = _console(
        "replay",
        "--import",
        user,
        "--policy",
        out,
        "--obstacles",
        0,
        "--drones",
        5,
        "--steps",
        30,
        "--resync",
        0,
        "--quiet",
        "--out",
        tmp_path / "rep",
    )
    assert proc.returncode in (0, 1), proc.stderr  # 1 would be the engines disagreeing, not a refusal
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize(
    "content, needle",
    [
        (None, "no such file"),
        ("raise RuntimeError('boom in user code')", "RuntimeError: boom in user code"),
        ("import sys; sys.exit(3)", "called exit(3)"),
    ],
)
def test_a_bad_import_is_one_line(tmp_path, content, needle):
    user = tmp_path / "bad.py"
    if content is not None:
        user.write_text(textwrap.dedent(content))
    _one_line(_console("models", "--import", user), needle)


def test_a_missing_module_is_one_line():
    _one_line(_console("models", "--import", "no_such_module_for_jaxflock"), "no module named")


def test_a_module_name_is_imported_from_the_working_directory(tmp_path):
    (tmp_path / "usermod.py").write_text(USER_FILE.format(name="from_module"))
    proc = _console("train", "--import", "usermod", "--approach", "nope", "--out", "x", cwd=tmp_path)
    _one_line(proc, "unknown approach 'nope'")  # the import ran; the approach name is still checked
    assert "from_module" in proc.stderr  # and the registered name is among the ones listed


def test_a_user_approach_may_not_take_a_shipped_name():
    with pytest.raises(ValueError, match="belongs to a shipped approach"):
        jaxflock.register_approach(dataclasses.replace(approaches.VECTOR2, name="vector1"))


QUIET_SCRIPT = """
import sys
import jax  # imported first, as a notebook does: jax sets TF_CPP_MIN_LOG_LEVEL itself
import jaxflock
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
env = jaxflock.FlockEnv(jaxflock.Scene.reference(0, n_drones=5), "test")
print(env.rollout(jaxflock.BoidsPolicy.option(4), steps=10).per_env()[0]["alive_end"])
"""


def test_the_library_mutes_xla_s_cache_lines_unless_the_user_chose_a_level(tmp_path):
    cache = str(tmp_path / "cache")
    env = {k: v for k, v in os.environ.items() if k != "TF_CPP_MIN_LOG_LEVEL"}

    def run(extra=None):
        proc = subprocess.run(
            [sys.executable, "-c", QUIET_SCRIPT, cache], capture_output=True, text=True, env=dict(env, **(extra or {}))
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        return proc.stderr

    run()  # fills the cache
    loud = run({"TF_CPP_MIN_LOG_LEVEL": "0"})  # the user's level is kept: programs load from the cache with XLA's lines
    if "SIGILL" not in loud:
        pytest.skip("this CPU's XLA logs nothing when it loads a cached program")
    assert "SIGILL" not in run()  # the library's default
