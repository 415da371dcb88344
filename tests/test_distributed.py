"""Training across processes (jax.distributed, gloo on CPU) equals one process
with as many devices: two ``jaxflock train`` processes on localhost against one
process with two forced host devices, fresh and resumed."""

import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from jaxflock.learning import distributed

# 8 envs x 10 steps x 29 members x 2 unrolls = 4,640 drone-steps per iteration
TRAIN = [
    "train",
    "--approach",
    "vector2",
    "--envs",
    "8",
    "--batch-size",
    "8",
    "--num-minibatches",
    "2",
    "--unroll-length",
    "10",
    "--episode-length",
    "200",
    "--hidden",
    "16,16",
    "--checkpoint-every",
    "3",
]
PER_ITERATION = 4640


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def env(**extra):
    """This environment without JAX's process variables or a cluster's (so --distributed finds none)."""
    e = {
        k: v
        for k, v in os.environ.items()
        if k not in distributed.ENV_VARS and k != "XLA_FLAGS" and not k.startswith(("SLURM_", "OMPI_", "PMI_"))
    }
    return dict(e, TF_CPP_MIN_LOG_LEVEL="3", **extra)


def cli(args, extra_env=None, timeout=600):
    return subprocess.Popen(
        [sys.executable, "-m", "jaxflock", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env(**(extra_env or {})),
    )


def finish(procs, timeout=600):
    outs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=timeout)
            outs.append((p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for rc, out, err in outs:
        assert rc == 0, err[-3000:]
    return outs


def two_processes(out, iterations, resume=False, use_env=False):
    port = free_port()
    args = TRAIN + ["--steps", str(iterations * PER_ITERATION), "--out", str(out)] + (["--resume"] if resume else [])
    procs = []
    for pid in (0, 1):
        if use_env:  # JAX's own variables instead of flags
            procs.append(
                cli(
                    args,
                    {
                        "JAX_COORDINATOR_ADDRESS": f"localhost:{port}",
                        "JAX_NUM_PROCESSES": "2",
                        "JAX_PROCESS_ID": str(pid),
                    },
                )
            )
        else:
            procs.append(
                cli(args + ["--coordinator", f"localhost:{port}", "--num-processes", "2", "--process-id", str(pid)])
            )
    return finish(procs)


def two_devices(out, iterations, resume=False):
    args = TRAIN + ["--steps", str(iterations * PER_ITERATION), "--out", str(out)] + (["--resume"] if resume else [])
    return finish([cli(args, {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})])


def leaves(run_dir):
    import jax

    from jaxflock.learning import checkpoint

    policy = checkpoint.load_policy(str(run_dir))
    return [np.asarray(x) for x in jax.tree_util.tree_leaves((policy.policy_params, policy.normalizer))]


def learning_columns(run_dir):
    """metrics.csv without the wall-clock columns."""
    import csv

    with open(os.path.join(run_dir, "metrics.csv")) as fh:
        rows = list(csv.DictReader(fh))
    timing = {"seconds", "drone_steps_per_s", "seconds_left"}
    return [{k: v for k, v in r.items() if k not in timing} for r in rows]


def assert_same_training(a, b):
    la, lb = leaves(a), leaves(b)
    assert len(la) == len(lb) > 4
    for x, y in zip(la, lb):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-6)
    assert learning_columns(a) == learning_columns(b)


@pytest.mark.slow
def test_two_processes_train_like_one_process_with_two_devices(tmp_path):
    (rc0, out0, err0), (rc1, out1, _) = two_processes(tmp_path / "procs", 3)
    two_devices(tmp_path / "devices", 3)
    assert "process 1 of 2: done" in out1 and "trained vector2" in out0
    assert "steps 13,920/13,920" in err0  # progress from process 0
    assert sorted(os.listdir(tmp_path / "procs" / "checkpoints")) == ["3"]
    assert len(learning_columns(tmp_path / "procs")) == 3
    assert_same_training(tmp_path / "procs", tmp_path / "devices")

    # resumed across processes (set up through JAX's own variables this time)
    two_processes(tmp_path / "procs", 6, resume=True, use_env=True)
    two_devices(tmp_path / "devices", 6, resume=True)
    assert sorted(os.listdir(tmp_path / "procs" / "checkpoints")) == ["3", "6"]
    assert [r["iteration"] for r in learning_columns(tmp_path / "procs")] == [str(i) for i in range(1, 7)]
    assert_same_training(tmp_path / "procs", tmp_path / "devices")


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--num-processes", "2"], "missing coordinator, process_id"),
        (["--coordinator", "nohost", "--num-processes", "2", "--process-id", "0"], "coordinator must be HOST:PORT"),
        (["--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "2"], "process_id must be in 0..1"),
        (["--distributed"], "--distributed found no cluster to join"),
    ],
)
def test_bad_process_settings_are_one_line(tmp_path, flags, message):
    proc = subprocess.run(
        [sys.executable, "-m", "jaxflock", *TRAIN, "--steps", "4640", "--out", str(tmp_path / "r"), *flags],
        capture_output=True,
        text=True,
        env=env(),
        timeout=120,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr
    assert not (tmp_path / "r").exists()


def test_environment_settings():
    assert not distributed.from_environment({}).requested
    cfg = distributed.from_environment(
        {"JAX_COORDINATOR_ADDRESS": "h:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}
    )
    assert (cfg.coordinator, cfg.num_processes, cfg.process_id) == ("h:1234", 4, 3)
    with pytest.raises(distributed.DistributedError, match="JAX_NUM_PROCESSES must be an integer, got 'four'"):
        distributed.from_environment(
            {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "four", "JAX_PROCESS_ID": "0"}
        )
    with pytest.raises(distributed.DistributedError, match="missing process_id"):
        distributed.from_environment({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2"})
    # one process asks for nothing to start
    assert distributed.initialize(distributed.DistributedConfig("h:1", 1, 0)) is False
