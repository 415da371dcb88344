"""Fault injection: every bad input, unwritable output, corrupted checkpoint
and interrupt ends in one line ``jaxflock: error: ...`` (exit 2) or
``jaxflock: interrupted`` (exit 130), with no traceback and no partial output."""

import contextlib
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from jaxflock import cli
from jaxflock.paths import LeaderPath

ENV = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
TINY_TRAIN = [
    "--approach",
    "weights",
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
DRONE_STEPS_PER_ITERATION = 2 * 5 * 4 * 29  # unrolls x unroll length x envs x members
QUICK_SIM = ["--obstacles", "0", "--drones", "3", "--steps", "20", "--quiet", "--no-plots"]


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line(code, err, needle=None, exit_code=2):
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert code == exit_code, err
    assert "Traceback" not in err, err
    assert len(lines) == 1 and lines[0].startswith("jaxflock: "), err
    if needle is not None:
        assert needle in lines[0], err


def listing(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, ds, fs in os.walk(root) for f in ds + fs)


@contextlib.contextmanager
def read_only_dir(tmp_path):
    """A directory nobody can write into, root included: a read-only tmpfs,
    else an immutable directory (chattr +i), else (not root) chmod 555."""
    d = tmp_path / "ro"
    d.mkdir()
    if (
        subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=1m", "tmpfs", str(d)], capture_output=True).returncode
        == 0
    ):
        try:
            yield d, "Read-only"
        finally:
            subprocess.run(["umount", str(d)], capture_output=True)
        return
    if shutil.which("chattr") and subprocess.run(["chattr", "+i", str(d)], capture_output=True).returncode == 0:
        try:
            yield d, "cannot be written"
        finally:
            subprocess.run(["chattr", "-i", str(d)], capture_output=True)
        return
    if os.geteuid() != 0:
        d.chmod(0o555)
        try:
            yield d, "permission denied"
        finally:
            d.chmod(0o755)
        return
    pytest.skip("no way to make a directory unwritable for root here (no mount, no chattr)")


# ------------------------------------------------------------ 1. bad --out
def test_out_is_an_existing_file(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--out", f)
    assert_one_line(code, err, "is an existing file")
    assert f.read_text() == "x"


@pytest.mark.parametrize("command", ["simulate", "evaluate", "replay"])
def test_out_that_cannot_be_written_is_refused_before_any_work(tmp_path, capsys, command):
    with read_only_dir(tmp_path) as (ro, _):
        argv = {
            "simulate": ["simulate", *QUICK_SIM],
            "evaluate": ["evaluate", "boids:4", "--scenes", "2", "--steps", "20", "--quiet"],
            "replay": ["replay", "--obstacles", "0", "--drones", "3", "--steps", "20", "--quiet"],
        }[command]
        t0 = time.perf_counter()
        code, _, err = run(capsys, *argv, "--out", ro / "sub" / "out")
        assert_one_line(code, err, "cannot be written")
        assert time.perf_counter() - t0 < 20  # refused up front, not after the run
        assert listing(ro) == []


def test_train_into_a_read_only_place(tmp_path, capsys):
    with read_only_dir(tmp_path) as (ro, _):
        code, _, err = run(capsys, "train", *TINY_TRAIN, "--steps", "100", "--out", ro / "run", "--quiet")
        assert_one_line(code, err, "cannot be written")


# ------------------------------------------------------------- 2. --path dir
def test_path_is_a_directory(tmp_path, capsys):
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--path", tmp_path, "--out", tmp_path / "o")
    assert_one_line(code, err, "is a directory")
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------- 3. resource bounds
@pytest.mark.parametrize("value", ["1000000000000", "1e30"])
def test_obstacle_counts_that_cannot_fit_name_the_estimate(tmp_path, capsys, value):
    code, _, err = run(capsys, "simulate", "--obstacles", value, "--quiet", "--out", tmp_path / "o")
    assert_one_line(code, err, "of memory; this machine has")
    assert "obstacles need about" in err and not (tmp_path / "o").exists()


def test_many_envs_and_drones_that_cannot_fit(tmp_path, capsys):
    code, _, err = run(capsys, "evaluate", "boids:1", "--drones", "100000000", "--out", tmp_path / "o")
    assert_one_line(code, err, "100,000,000 drones")


# ------------------------------------------------------ 4. broken checkpoints
@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "run"
    assert (
        cli.main(["train", *TINY_TRAIN, "--steps", "3000", "--checkpoint-every", "1", "--out", str(out), "--quiet"])
        == 0
    )
    return out


def _copy_run(trained_run, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(trained_run, dst)
    return dst


def _latest_step_dir(run_dir):
    steps = sorted((p for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit()), key=lambda p: int(p.name))
    return steps[-1]


def _truncate(path, keep=0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


@pytest.mark.parametrize("victim", ["data", "config_metadata", "_METADATA", "delete_policy"])
def test_corrupted_checkpoint_is_one_line_naming_it(trained_run, tmp_path, capsys, victim):
    run_dir = _copy_run(trained_run, tmp_path)
    step = _latest_step_dir(run_dir)
    if victim == "data":
        files = [
            p
            for p in (step / "policy").rglob("*")
            if p.is_file() and p.stat().st_size > 64 and "METADATA" not in p.name and p.suffix != ".json"
        ]
        assert files
        for f in files:
            _truncate(f, 0.3)
    elif victim == "config_metadata":
        _truncate(step / "config" / "metadata")
    elif victim == "_METADATA":
        targets = list((step / "policy").rglob("_METADATA"))
        assert targets
        for f in targets:
            _truncate(f)
    else:
        shutil.rmtree(step / "policy")
    for argv in (
        ["simulate", "--policy", run_dir, *QUICK_SIM, "--out", tmp_path / "sim"],
        ["evaluate", run_dir, "--scenes", "2", "--steps", "20", "--quiet", "--out", tmp_path / "ev"],
    ):
        code, _, err = run(capsys, *argv)
        assert_one_line(code, err, "checkpoint")
        assert str(run_dir) in err
    assert not (tmp_path / "sim").exists() and not (tmp_path / "ev").exists()


def test_checkpoint_of_another_shape_is_refused(trained_run, tmp_path, capsys):
    run_dir = _copy_run(trained_run, tmp_path)
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["policy_hidden_layer_sizes"] == [8, 8]
    # the stored configuration says 16 wide; the stored arrays are 8 wide
    meta = _latest_step_dir(run_dir) / "config" / "metadata"
    saved = json.loads(meta.read_text())
    saved["policy_hidden_layer_sizes"] = [16, 16]
    meta.write_text(json.dumps(saved))
    code, _, err = run(capsys, "simulate", "--policy", run_dir, *QUICK_SIM, "--out", tmp_path / "sim")
    assert_one_line(code, err, "checkpoint")


# ------------------------------------------------------- 5. half-written output
def test_a_directory_where_a_result_file_goes(tmp_path, capsys):
    out = tmp_path / "out"
    (out / "series.json").mkdir(parents=True)
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--out", out)
    assert_one_line(code, err, "'series.json'")
    assert listing(out) == ["series.json"]


def test_empty_path_codes_leave_no_output_dir(tmp_path, capsys):
    f = tmp_path / "empty.json"
    f.write_text(json.dumps({"start": {"position": [0, 0, 8]}, "codes": ""}))
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--path", f, "--out", tmp_path / "o")
    assert_one_line(code, err, "has no steps")
    assert not (tmp_path / "o").exists()


def test_a_failure_while_writing_leaves_the_old_result(tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    assert run(capsys, "simulate", *QUICK_SIM, "--out", out)[0] == 0
    before = (out / "summary.json").read_text()

    def broken(*a, **k):
        raise OSError(28, "No space left on device", str(out / "series.json"))

    monkeypatch.setattr(json, "dump", lambda obj, fh, **k: broken() if "timing" in obj else fh.write("{}"))
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--steps", "10", "--out", out)
    assert_one_line(code, err, "No space left")
    assert (out / "summary.json").read_text() == before  # the old, complete result is untouched
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


# ------------------------------------------------ 6-7. interrupts and resume
def _metrics_iterations(run_dir):
    with open(run_dir / "metrics.csv", newline="") as fh:
        return [int(r["iteration"]) for r in csv.DictReader(fh)]


def _compiling(out):
    return out.is_dir() and not (out / "metrics.csv").exists()


def _training(out):
    return (out / "metrics.csv").exists() and len(_metrics_iterations(out)) >= 2


def _saving(out):
    ck = out / "checkpoints"
    return ck.is_dir() and any("tmp" in p.name for p in ck.iterdir())


def _wait_for(condition, out, proc, timeout=120.0):
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        if proc.poll() is not None:
            pytest.fail("training ended before the moment to interrupt")
        try:
            if condition(out):
                return
        except (OSError, ValueError):  # a file caught half-written by the poll
            pass
        time.sleep(0.002)
    pytest.fail(f"{condition.__name__} never happened")


@pytest.mark.slow
@pytest.mark.parametrize("moment", [_compiling, _training, _saving], ids=["compiling", "training", "saving"])
def test_sigint_anywhere_in_training_is_quiet_and_resumable(tmp_path, moment):
    out = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "jaxflock",
        "train",
        *TINY_TRAIN,
        "--steps",
        "3e6",
        "--checkpoint-every",
        "1",
        "--out",
        str(out),
        "--quiet",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    try:
        _wait_for(moment, out, proc)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert_one_line(proc.returncode, err, "interrupted", exit_code=130)
    assert not [p for p in (out / "checkpoints").iterdir() if "tmp" in p.name]  # no half-written save
    restored = max(int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit())
    assert _metrics_iterations(out)[-1] == restored  # logged up to the last complete checkpoint
    more = str((restored + 2) * DRONE_STEPS_PER_ITERATION)  # two iterations past the checkpoint
    at = cmd.index("--steps") + 1
    resumed = subprocess.run(
        cmd[:at] + [more] + cmd[at + 1 :] + ["--resume"], capture_output=True, text=True, env=ENV, timeout=300
    )
    assert resumed.returncode == 0, resumed.stderr
    its = _metrics_iterations(out)
    assert its == list(range(1, restored + 3)), "metrics.csv must hold every iteration once"


def test_resume_cuts_metrics_back_to_the_checkpoint(trained_run, tmp_path, capsys):
    run_dir = _copy_run(trained_run, tmp_path)
    its = _metrics_iterations(run_dir)
    # pretend the process logged two more iterations and died before their checkpoint
    with open(run_dir / "metrics.csv", "a", newline="") as fh:
        w = csv.writer(fh)
        with open(run_dir / "metrics.csv", newline="") as rd:
            last = list(csv.reader(rd))[-1]
        for extra in (its[-1] + 1, its[-1] + 2):
            w.writerow([str(extra)] + last[1:])
    more = (its[-1] + 1) * DRONE_STEPS_PER_ITERATION
    code, _, err = run(
        capsys,
        "train",
        *TINY_TRAIN,
        "--steps",
        more,
        "--checkpoint-every",
        "1",
        "--resume",
        "--out",
        run_dir,
        "--quiet",
    )
    assert code == 0, err
    after = _metrics_iterations(run_dir)
    assert after == list(range(1, after[-1] + 1)) and after[-1] > its[-1]


# ----------------------------------------------------- 8. mixing two runs
def test_new_run_into_a_used_directory_is_refused_unless_overwrite(trained_run, tmp_path, capsys):
    run_dir = _copy_run(trained_run, tmp_path)
    code, _, err = run(capsys, "train", *TINY_TRAIN, "--steps", "100", "--out", run_dir, "--quiet")
    assert_one_line(code, err, "--overwrite")
    code, _, err = run(capsys, "train", *TINY_TRAIN, "--steps", "100", "--out", run_dir, "--quiet", "--overwrite")
    assert code == 0, err
    from jaxflock.learning import checkpoint

    _, step = checkpoint.load_config(str(run_dir))
    assert step == max(_metrics_iterations(run_dir))  # only the new run's checkpoints are left
    stranger = tmp_path / "photos"
    stranger.mkdir()
    (stranger / "cat.jpg").write_text("meow")
    code, _, err = run(capsys, "train", *TINY_TRAIN, "--steps", "100", "--out", stranger, "--quiet", "--overwrite")
    assert_one_line(code, err, "not a training run directory")
    assert (stranger / "cat.jpg").read_text() == "meow"


# ------------------------------------------------------------ 9. unsafe paths
def test_path_start_under_the_floor_or_inside_an_obstacle(tmp_path, capsys):
    from jaxflock.scene import Scene

    under = tmp_path / "under.json"
    LeaderPath([0] * 10, [0, 0, 0.05], name="under").save(under)
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--path", under, "--out", tmp_path / "o")
    assert_one_line(code, err, "starts under the floor: step 0 at (0.000, 0.000, 0.050)")
    c = Scene.reference(750).centres[0]
    inside = tmp_path / "inside.json"
    LeaderPath([0] * 10, c, name="inside").save(inside)
    code, _, err = run(
        capsys,
        "simulate",
        "--obstacles",
        "750",
        "--drones",
        "3",
        "--steps",
        "5",
        "--quiet",
        "--no-plots",
        "--path",
        inside,
        "--out",
        tmp_path / "o",
    )
    assert_one_line(code, err, "starts inside obstacle 0")
    dive = tmp_path / "dive.json"
    LeaderPath([3] * 400, [0, 0, 8], name="dive").save(dive)
    code, _, err = run(capsys, "evaluate", "boids:4", "--path", dive, "--scenes", "2", "--out", tmp_path / "o")
    assert_one_line(code, err, "leaves the world: at step")
    assert not (tmp_path / "o").exists()
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--path", under, "--allow-unsafe-path", "--out", tmp_path / "o")
    assert code == 0, err


# -------------------------------------------------------------- 10. weights
def test_negative_and_nan_weights_name_the_value(tmp_path, capsys):
    code, _, err = run(capsys, "simulate", "--weights", "-1,1,1,1,1", "--out", tmp_path / "o")
    assert_one_line(code, err, "got -1.0")
    code, _, err = run(capsys, "simulate", "--weights", "1,nan,1,1,1", "--out", tmp_path / "o")
    assert_one_line(code, err, "cohesion must be a finite number >= 0, got nan")
    assert "np.float64" not in err


# ------------------------------------------------------------ property tests
def _looks_like_a_path(data) -> bool:
    return isinstance(data, dict) and isinstance(data.get("start"), dict) and "codes" in data


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(
            st.sampled_from(["start", "codes", "position", "yaw", "pitch", "format", "name", "x"])
            | st.text(max_size=5),
            inner,
            max_size=4,
        )
    ),
    max_leaves=12,
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=st.one_of(st.binary(max_size=200), json_values.map(lambda v: json.dumps(v).encode())))
def test_random_path_files_are_one_line_errors(tmp_path_factory, payload):
    root = tmp_path_factory.mktemp("prop")
    try:
        assume(not _looks_like_a_path(json.loads(payload)))
    except (ValueError, UnicodeDecodeError):
        pass
    f = root / "path.json"
    f.write_bytes(payload)
    before = listing(root)
    proc_err = _in_process(["simulate", *QUICK_SIM, "--path", str(f), "--out", str(root / "o")])
    code, err = proc_err
    assert_one_line(code, err)
    assert listing(root) == before


OPTIONS = {
    "simulate": [
        "--obstacles",
        "--drones",
        "--envs",
        "--steps",
        "--speed",
        "--radius",
        "--option",
        "--weights",
        "--seed",
        "--chunk",
        "--layout",
        "--approach",
    ],
    "evaluate": ["--scenes", "--obstacles", "--drones", "--steps", "--suite", "--seed"],
    "train": ["--approach", "--set", "--steps", "--envs", "--seed", "--hidden", "--learning-rate"],
}


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(command=st.sampled_from(sorted(OPTIONS)), data=st.data())
def test_random_arguments_are_one_line_errors(tmp_path_factory, command, data):
    root = tmp_path_factory.mktemp("args")
    option = data.draw(st.sampled_from(OPTIONS[command]))
    junk = st.text(
        alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), min_size=1, max_size=12
    )
    # a value no option takes: letters glued to numbers, signs, commas, blanks or junk
    value = data.draw(
        st.one_of(
            junk.filter(lambda t: not t.strip().lstrip("-").replace(".", "").isdigit()),
            st.sampled_from(["-1", "-1e9", "nan", "inf", "1e400", "0x10", "1,2", " ", "--"]),
        )
    )
    argv = [command, option, value, "--out", str(root / "o")]
    if command == "evaluate":
        argv.insert(1, "boids:4")
    if command == "train":
        argv += ["--approach", "weights"] if option != "--approach" else []
    code, err = _in_process(argv, stub_commands=True)
    if code == 0:
        return  # the value happened to be valid for that option: the stub ran
    assert_one_line(code, err)
    assert listing(root) == []


def _in_process(argv, stub_commands=False):
    """Run the CLI, capturing stderr; with ``stub_commands`` a parse that
    succeeds runs nothing (returns 0)."""
    import io
    from contextlib import redirect_stderr, redirect_stdout

    err, out = io.StringIO(), io.StringIO()
    saved = {}
    if stub_commands:
        for name in ("cmd_simulate", "cmd_evaluate", "cmd_train"):
            saved[name] = getattr(cli, name)
            setattr(cli, name, lambda args: 0)
    try:
        with redirect_stderr(err), redirect_stdout(out):
            code = cli.main(argv)
    finally:
        for name, fn in saved.items():
            setattr(cli, name, fn)
    return code, err.getvalue()
