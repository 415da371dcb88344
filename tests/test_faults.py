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
from jaxflock.sim.paths import LeaderPath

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
@pytest.mark.parametrize("value", ["2000000000", "1e9"])
def test_obstacle_counts_that_cannot_fit_name_the_estimate(tmp_path, capsys, value):
    code, _, err = run(capsys, "simulate", "--obstacles", value, "--quiet", "--out", tmp_path / "o")
    assert_one_line(code, err, "of memory; this machine has")
    assert "obstacles need about" in err and not (tmp_path / "o").exists()


@pytest.mark.parametrize("value", ["1000000000000", "1e30", "9223372036854775807"])
def test_counts_beyond_int32_are_refused_by_range(tmp_path, capsys, value):
    code, _, err = run(capsys, "simulate", "--obstacles", value, "--quiet", "--out", tmp_path / "o")
    assert_one_line(code, err, "--obstacles must be")
    assert "2147483647" in err and not (tmp_path / "o").exists()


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
    assert_one_line(code, err, "no space left")
    assert str(out) in err  # names --out, not the temporary directory it was written in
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
    from jaxflock.sim.scene import Scene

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
    assert_one_line(code, err, "cohesion must be a finite number in [0, 1e+06], got nan")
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


# ------------------------------------- the 19 cases of the hostile round (issue 22)
def _console(*argv, env=None, timeout=180):
    """The console entry (``python -m jaxflock``), as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "jaxflock", *map(str, argv)],
        capture_output=True,
        text=True,
        env=env or ENV,
        timeout=timeout,
    )


@pytest.mark.slow
@pytest.mark.parametrize("victim", ["data", "wider_config"])
def test_corrupted_checkpoint_prints_nothing_after_its_line(trained_run, tmp_path, victim):
    # orbax's worker threads printed "Event loop is closed" tracebacks at exit (case 1)
    run_dir = _copy_run(trained_run, tmp_path)
    step = _latest_step_dir(run_dir)
    if victim == "data":
        for f in (step / "policy").rglob("*"):
            if f.is_file() and "/d/" in str(f):
                _truncate(f, 0.0)
    else:
        meta = step / "config" / "metadata"
        saved = json.loads(meta.read_text())
        saved["policy_hidden_layer_sizes"] = [128, 128]
        meta.write_text(json.dumps(saved))
    for _ in range(3):  # the noise came in most tries, not all
        proc = _console("simulate", "--policy", run_dir, *QUICK_SIM, "--out", tmp_path / "sim")
        assert_one_line(proc.returncode, proc.stderr, "checkpoint")
    assert not (tmp_path / "sim").exists()


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.05, 0.15, 0.3, 0.6, 1.0])
def test_ctrl_c_from_the_first_instant(tmp_path, delay):
    # case 2: before jax was imported a traceback came; inside a gc callback it was dropped.
    # An interrupt inside Python's own start-up, before the package is imported, is Python's
    # (the documented limit): on a loaded machine the earliest delay can land there, so such
    # a try is made again a little later, and every try that reached jaxflock is judged
    for attempt in range(5):
        out = tmp_path / f"o{attempt}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "jaxflock", "simulate", *QUICK_SIM, "--steps", "400", "--out", str(out)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV,
        )
        time.sleep(delay + 0.05 * attempt)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        in_start_up = proc.returncode != 130 and "jaxflock" not in err.replace("jaxflock: ", "")
        if not in_start_up:
            break
    assert not in_start_up, f"every try was interrupted inside Python's own start-up: {err[-300:]}"
    assert_one_line(proc.returncode, err, "interrupted", exit_code=130)
    assert not out.exists()


def test_huge_weights_are_refused(tmp_path, capsys):
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--weights", "1e308,1e308,1e308,1e308,1e308", "--out", tmp_path)
    assert_one_line(code, err, "got 1e+308")


@pytest.mark.parametrize("command", ["simulate", "evaluate", "replay"])
@pytest.mark.parametrize("seed", ["1e30", "9223372036854775807", "4294967296", "-1", "nan"])
def test_seeds_that_jax_would_alias_are_refused(tmp_path, capsys, command, seed):
    # case 4: PRNGKey keeps 32 bits, so 2**32 drew the scenes of seed 0
    argv = [command, "--seed", seed, "--out", tmp_path / "o"]
    if command == "evaluate":
        argv.insert(1, "boids:4")
    code, _, err = run(capsys, *argv)
    assert_one_line(code, err, "--seed must be")
    assert repr(seed) in err and not (tmp_path / "o").exists()


def _path_file(tmp_path, **changes):
    data = LeaderPath.load("test").to_json()
    start = dict(data["start"], **changes.pop("start", {}))
    data.update(changes, start=start)
    f = tmp_path / "p.json"
    f.write_text(json.dumps(data))
    return f


@pytest.mark.parametrize(
    "changes, needle",
    [
        ({"start": {"yaw": 1e308}}, "start yaw must be <= 1000"),
        ({"start": {"pitch": -1e300}}, "start pitch must be >= -1000"),
        ({"start": {"position": ["0", "0", "7"]}}, "start position x must be a number, got '0'"),
        ({"start": {"position": [0.0, 1e307, 7.0]}}, "start position y must be <="),
        ({"version": 99}, "version is 99"),
    ],
)
def test_path_file_numbers_are_checked(tmp_path, capsys, changes, needle):
    # case 5 and the doubtful ones: a yaw of 1e308 flew NaN; version 99 and text positions passed
    f = _path_file(tmp_path, **changes)
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--path", f, "--out", tmp_path / "o")
    assert_one_line(code, err, needle)
    assert not (tmp_path / "o").exists()


def test_unsafe_start_names_the_file(tmp_path, capsys):
    f = _path_file(tmp_path, name="my path", start={"position": [0.0, 0.0, -3.0]})
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--path", f, "--out", tmp_path / "o")
    assert_one_line(code, err, str(f))


def test_resync_longer_than_the_episode_runs(tmp_path, capsys):
    # case 6: the window sized a recorded chunk of 1e12 steps (720 TB)
    code, out, err = run(
        capsys, "replay", "--resync", "1e9", "--steps", "5", "--obstacles", "0", "--quiet", "--out", tmp_path / "o"
    )
    assert code == 0, err
    assert json.loads((tmp_path / "o" / "parity_report.json").read_text())


@pytest.mark.parametrize("argv", [["replay", "--gui", "--steps", "5"], ["record", "--out", "flight.json"]])
def test_no_x_server_is_one_line(tmp_path, capsys, monkeypatch, argv):
    # case 7: PyBullet ended the process with "cannot connect to X server"
    monkeypatch.setenv("DISPLAY", ":97")  # no server listens there
    monkeypatch.chdir(tmp_path)
    code, _, err = run(capsys, *argv)
    assert_one_line(code, err, "DISPLAY=':97'")
    assert listing(tmp_path) == []


def test_layouts_into_a_full_device_or_a_missing_folder(tmp_path, capsys):
    # case 8: a 0-byte file was left behind and the message named no path
    before = sorted(os.listdir("/dev"))
    code, _, err = run(capsys, "layouts", "--write", "/dev/full")
    assert_one_line(code, err, "'/dev/full'")
    assert sorted(os.listdir("/dev")) == before
    code, _, err = run(capsys, "layouts", "--write", tmp_path / "nowhere" / "x.md")
    assert_one_line(code, err, str(tmp_path / "nowhere" / "x.md"))
    assert ".partial" not in err


def test_long_out_names(tmp_path, capsys):
    # case 9: a valid 250-character name was refused only after the run
    ok = tmp_path / ("d" * 250)
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--out", ok)
    assert code == 0, err
    assert (ok / "summary.json").exists()
    t0 = time.perf_counter()
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--steps", "1000", "--out", tmp_path / ("e" * 300))
    assert_one_line(code, err, "longer than")
    assert time.perf_counter() - t0 < 5.0  # before the run, not after it


def test_a_nearly_full_disk_is_refused_before_the_work(tmp_path, capsys, monkeypatch):
    # case 10: train on a full file system printed 934 lines; simulate failed after the run
    real = os.statvfs

    class Full:
        def __init__(self, st):
            self.f_bavail, self.f_frsize = 3, st.f_frsize

    monkeypatch.setattr(os, "statvfs", lambda p: Full(real(p)))
    for argv in (["simulate", *QUICK_SIM], ["train", *TINY_TRAIN, "--steps", "3000", "--quiet"]):
        code, _, err = run(capsys, *argv, "--out", tmp_path / "o")
        assert_one_line(code, err, "free on its device")
        assert not (tmp_path / "o").exists()


TRAIN_FLAG_CASES = [
    ("--entropy-cost", "nan", "finite"),
    ("--entropy-cost", "inf", "finite"),
    ("--entropy-cost", "-5", ">= 0"),
    ("--discounting", "2", "<= 1"),
    ("--discounting", "0", "> 0"),
    ("--learning-rate", "1e308", "<= 1"),
    ("--episode-length", "0", "positive integer"),
    ("--episode-length", "-3", "positive integer"),
    ("--episode-length", "2.5", "an integer"),
    ("--unroll-length", "1e30", "an integer"),
    ("--reward-scaling", "-0", "> 0"),
    ("--seed", "10000", "<= 9999"),
]


@pytest.mark.parametrize("flag, value, needle", TRAIN_FLAG_CASES)
def test_train_flags_are_checked_like_the_config(tmp_path, capsys, flag, value, needle):
    # cases 11-12: nan, negative and out-of-range hyperparameters trained (or crashed in a scan)
    code, _, err = run(capsys, "train", *TINY_TRAIN, flag, value, "--out", tmp_path / "o")
    assert_one_line(code, err, needle)
    assert flag in err and repr(value) in err
    assert not (tmp_path / "o").exists()


TOML_CASES = [
    ("gae_lambda = 5", "gae_lambda must be <= 1"),
    ("entropy_cost = inf", "entropy_cost must be a finite number"),
    ("entropy_cost = nan", "entropy_cost must be a finite number"),
    ("policy_hidden_layer_sizes = [64.5, 64]", "policy_hidden_layer_sizes must be"),
    ('policy_hidden_layer_sizes = "64"', "policy_hidden_layer_sizes must be a list"),
    ('random_starts = "no"', "random_starts must be true or false, got 'no'"),
    ("random_starts = 1", "random_starts must be true or false, got 1"),
    ("value_hidden_layer_sizes = [64, -1]", "value_hidden_layer_sizes must be"),
    ('max_grad_norm = "x"', "max_grad_norm must be a number, got 'x'"),
    ("num_envs = 32.0", "num_envs must be an integer"),
    ("episode_length = -3", "episode_length must be a positive integer"),
    ("clipping_epsilon = 1.5", "clipping_epsilon must be < 1"),
    ("vf_loss_coefficient = -1", "vf_loss_coefficient must be >= 0"),
    ('minibatch_unit = "cell"', "minibatch_unit must be one of swarm, drone"),
    ('advantages = "never"', "advantages must be one of minibatch, rollout"),
    ("seed = 1e30", "seed must be an integer"),
]


@pytest.mark.parametrize("line, needle", TOML_CASES)
def test_recipe_values_are_typed(tmp_path, capsys, line, needle):
    # cases 11, 13-15: a string "64" trained a [6, 4] network; "no" was truthy; tracers crashed
    recipe = tmp_path / "r.toml"
    recipe.write_text(f'[train]\napproach = "weights"\n{line}\n')
    code, _, err = run(capsys, "train", "--config", recipe, "--out", tmp_path / "o")
    assert_one_line(code, err, needle)
    assert str(recipe) in err
    assert not (tmp_path / "o").exists()


def test_train_memory_is_estimated_before_anything(tmp_path, capsys):
    # case 16: 100,000 drones x 4 envs ran into the OOM killer after three minutes
    recipe = tmp_path / "big.toml"
    recipe.write_text('[train]\napproach = "vector1"\nn_drones = 100000\n')
    t0 = time.perf_counter()
    code, _, err = run(capsys, "train", "--config", recipe, "--envs", "4", "--out", tmp_path / "o")
    assert_one_line(code, err, "of memory; this machine has")
    assert "100,000 drones" in err and time.perf_counter() - t0 < 10
    assert not (tmp_path / "o").exists()
    code, _, err = run(capsys, "simulate", "--drones", "100000", "--out", tmp_path / "o")
    assert_one_line(code, err, "100,000 drones")


def test_memory_estimate_follows_the_measured_crowd():
    # the estimate was 1.6 GB where 100,000 drones used over 6.4 GB: the start crowd sizes the lists
    from jaxflock.sim import memory, neighbours
    from jaxflock.sim.params import size_neighbour_list
    from jaxflock.sim.scene import Scene

    assert memory.LIST_ABOVE == neighbours.LIST_ABOVE
    n = 2000
    spec = size_neighbour_list([Scene.reference(0, n_drones=n)], [LeaderPath.load("test")])
    slots = spec.capacity + spec.budget  # measured by the sizing itself
    assert 0.8 * memory.LIST_SLOTS_PER_DRONE * n < slots < 1.5 * memory.LIST_SLOTS_PER_DRONE * n
    assert memory.estimate_memory(1, n, 0) >= memory.list_memory(spec, 1, n) * 0.8


def test_a_second_writer_is_refused_naming_the_holder(trained_run, tmp_path, capsys):
    # case 17: two trains into one --out both "succeeded" with metrics written twice
    from jaxflock.outputs import RunLock

    run_dir = _copy_run(trained_run, tmp_path)
    before = (run_dir / "metrics.csv").read_text()
    with RunLock(str(run_dir)):
        for extra in (["--resume"], ["--overwrite"]):
            code, _, err = run(capsys, "train", *TINY_TRAIN, "--steps", "6000", "--out", run_dir, "--quiet", *extra)
            assert_one_line(code, err, f"being written by process {os.getpid()}")
    assert (run_dir / "metrics.csv").read_text() == before
    assert not (run_dir / ".jaxflock.lock").exists()  # released with the holder
    code, _, err = run(capsys, "train", *TINY_TRAIN, "--steps", "6000", "--out", run_dir, "--quiet", "--resume")
    assert code == 0, err


def test_an_unusable_cache_is_skipped_with_one_warning(tmp_path):
    # case 18: a file where the cache goes ended the run with FileExistsError
    from jaxflock.runtime import enable_compilation_cache

    blocker = tmp_path / "file"
    blocker.write_text("x")
    warned = []
    for where in (blocker, blocker / "below"):
        assert enable_compilation_cache(str(where), warn=warned.append) is None
    assert len(warned) == 2 and all("running without it" in w for w in warned)
    env = dict(ENV, JAXFLOCK_CACHE_DIR=str(blocker))
    proc = _console("simulate", *QUICK_SIM, "--out", tmp_path / "o", env=env)
    assert proc.returncode == 0, proc.stderr
    assert [line for line in proc.stderr.splitlines() if line.strip()] == [
        f"jaxflock: warning: compilation cache {str(blocker)!r} is not usable (a file is in the way); "
        "running without it"
    ]


@pytest.mark.parametrize(
    "damage, needle",
    [(lambda m: m["config"].pop("approach"), "KeyError"), (lambda m: m.update(validation=[1, 2]), "malformed")],
)
def test_models_table_checks_every_file_before_printing(tmp_path, capsys, monkeypatch, damage, needle):
    # case 19: a KeyError came after part of the table was printed
    from jaxflock.cli import models
    from jaxflock.learning.shipped import MODELS_DIR

    shutil.copytree(MODELS_DIR, tmp_path / "models")
    meta_file = tmp_path / "models" / "weights_small" / "model.json"
    meta = json.loads(meta_file.read_text())
    damage(meta)
    meta_file.write_text(json.dumps(meta))
    monkeypatch.setattr(models, "MODELS_DIR", str(tmp_path / "models"))
    monkeypatch.setattr(models, "shipped_models", lambda: sorted(os.listdir(tmp_path / "models")))
    code, out, err = run(capsys, "models")
    assert_one_line(code, err, needle)
    assert str(meta_file) in err and out == ""


def test_models_into_a_closed_pipe_is_quiet():
    proc = subprocess.run(
        f"{sys.executable} -m jaxflock models | head -c 1", shell=True, capture_output=True, text=True, env=ENV
    )
    assert proc.stderr == "" and proc.stdout == "m"


def test_a_checkpoint_directory_is_a_policy(trained_run, tmp_path, capsys):
    # doubtful case: the help said "a run directory or checkpoint"; a checkpoint was refused
    step = _latest_step_dir(trained_run)
    code, _, err = run(capsys, "simulate", "--policy", step, *QUICK_SIM, "--out", tmp_path / "o")
    assert code == 0, err
    code, _, err = run(capsys, "simulate", "--policy", step.parent / "99999", *QUICK_SIM, "--out", tmp_path / "p")
    assert_one_line(code, err, "99999")


def test_a_model_with_non_finite_parameters_is_refused(tmp_path, capsys):
    # doubtful case: a NaN-filled model loaded and flew NaN without a word
    import numpy as np

    from jaxflock.learning.shipped import MODELS_DIR

    model = tmp_path / "nanmodel"
    shutil.copytree(os.path.join(MODELS_DIR, "weights_small"), model)
    with np.load(model / "policy.npz") as data:
        arrays = {k: data[k] for k in data.files}
    first = sorted(k for k in arrays if arrays[k].dtype.kind == "f")[0]
    arrays[first] = np.full_like(arrays[first], np.nan)
    np.savez(model / "policy.npz", **arrays)
    code, _, err = run(capsys, "simulate", "--policy", model, *QUICK_SIM, "--out", tmp_path / "o")
    assert_one_line(code, err, "non-finite parameters")
    assert not (tmp_path / "o").exists()


def test_api_scene_of_a_billion_obstacles_is_refused_at_once():
    from jaxflock.sim.scene import Scene

    t0 = time.perf_counter()
    with pytest.raises(ValueError, match="1,000,000,000 obstacles need about"):
        Scene.reference(obstacles=10**9)
    assert time.perf_counter() - t0 < 2.0


# ------------------------------------------- fuzzing every numeric flag and recipe
SPECIAL_NUMBERS = ["nan", "inf", "-inf", "-0", "0", "1e308", "-1e308", str(2**63), str(2**31), "1e-320", "2.5"]


def _numeric_flags():
    """(command, flag) for every option of every command whose value is parsed as a number."""
    import argparse

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    found = []
    for command, p in sorted(sub.choices.items()):
        for action in p._actions:
            if action.option_strings and action.type is not None and action.nargs is None:
                found.append((command, action.option_strings[-1]))
    return found


NUMERIC_FLAGS = _numeric_flags()


def test_the_fuzzed_flags_cover_every_command():
    # the fuzzing below reaches every command that takes a number, not a hand-kept list
    assert {c for c, _ in NUMERIC_FLAGS} >= {"simulate", "evaluate", "replay", "train", "record"}
    assert ("train", "--entropy-cost") in NUMERIC_FLAGS and ("replay", "--resync") in NUMERIC_FLAGS


def _accepted_values_are_sane(namespace):
    import math

    for name, value in vars(namespace).items():
        if isinstance(value, bool) or not isinstance(value, (int, float, tuple)):
            continue
        for v in value if isinstance(value, tuple) else (value,):
            assert math.isfinite(v), (name, value)
            assert abs(v) <= 10**15, (name, value)


@settings(max_examples=150, deadline=None)
@given(flag=st.sampled_from(NUMERIC_FLAGS), value=st.sampled_from(SPECIAL_NUMBERS))
def test_special_numbers_in_every_numeric_flag(flag, value):
    command, option = flag
    argv = [command, option, value, "--out", "/nonexistent/never-written"]
    if command == "evaluate":
        argv.insert(1, "boids:4")
    parser = cli.build_parser()
    try:
        namespace = parser.parse_args(cli.attach_dash_values(parser, argv))
    except SystemExit:  # refused: it must be the one line of the real command
        code, err = _in_process(argv, stub_commands=True)
        assert_one_line(code, err, option)
        return
    _accepted_values_are_sane(namespace)  # accepted: finite, and within what counts and shapes hold


PPO_KEYS = sorted(f for f in __import__("jaxflock.learning.config", fromlist=["FIELD_CHECKS"]).FIELD_CHECKS)
toml_values = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "-0", "0", "1e308", "9223372036854775807", "-1", "0.5", "2.5", "3"]),
    st.sampled_from(['"no"', '"64"', "true", "false", "[]", "[64.5]", "[64, -1]", "[8, 8]", '"x"', "{}"]),
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(items=st.dictionaries(st.sampled_from(PPO_KEYS), toml_values, min_size=1, max_size=3))
def test_random_recipes_are_typed_or_one_line(tmp_path_factory, items):
    import dataclasses
    import math

    from jaxflock.results.experiment import load_experiment

    root = tmp_path_factory.mktemp("toml")
    recipe = root / "r.toml"
    body = "".join(f"{k} = {v}\n" for k, v in items.items())
    recipe.write_text(f'[train]\napproach = "weights"\n{body}')
    try:
        exp = load_experiment(str(recipe))
    except ValueError as err:
        assert str(recipe) in str(err) and "\n" not in str(err)
        return
    cfg = exp.ppo  # accepted: every field has its declared type, every number is finite
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if f.type in ("bool",):
            assert isinstance(v, bool), (f.name, v)
        if f.type in ("int",):
            assert isinstance(v, int) and not isinstance(v, bool), (f.name, v)
        if f.type in ("float", "float | None") and v is not None:
            assert isinstance(v, float) and math.isfinite(v), (f.name, v)
        if f.type == "tuple[int, ...]":
            assert all(isinstance(x, int) and x >= 1 for x in v), (f.name, v)


def test_a_kernel_that_cannot_be_built_is_recorded_as_off(tmp_path, capsys, monkeypatch):
    # doubtful case: --sgd-kernel without a compiler recorded sgd_kernel: true though JAX code ran
    from jaxflock.native import mlp_kernel

    monkeypatch.setattr(mlp_kernel, "available", lambda: False)
    out = tmp_path / "run"
    code, _, err = run(capsys, "train", *TINY_TRAIN, "--steps", "600", "--sgd-kernel", "--quiet", "--out", out)
    assert code == 0, err
    assert json.loads((out / "config.json").read_text()).get("sgd_kernel", False) is False


def test_an_interrupt_python_would_drop_is_delivered_again(monkeypatch):
    # case 2's middle window: a KeyboardInterrupt raised inside XLA's gc callback was printed
    # as "Exception ignored" and dropped, and the run went on to exit 0
    import gc
    import sys as _sys

    from jaxflock.runtime import deliver_lost_interrupts

    monkeypatch.setattr(_sys, "unraisablehook", _sys.unraisablehook)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        deliver_lost_interrupts()

        class Dropped:
            def __del__(self):
                raise KeyboardInterrupt  # what Python hands to sys.unraisablehook

        with pytest.raises(KeyboardInterrupt):
            Dropped()
            gc.collect()
            time.sleep(2.0)  # the re-sent signal lands here, in ordinary code
    finally:
        signal.signal(signal.SIGINT, previous)


# ------------------------------------------------ the second hostile round
@pytest.mark.slow
@pytest.mark.parametrize("name, value", [("JAX_PLATFORMS", "banana"), ("JAX_ENABLE_X64", "banana")])
def test_a_bad_jax_variable_is_one_line_naming_it(tmp_path, name, value):
    proc = _console("simulate", *QUICK_SIM, "--out", tmp_path / "o", env=dict(ENV, **{name: value}))
    assert_one_line(proc.returncode, proc.stderr, "JAX cannot start here")
    assert name in proc.stderr and not (tmp_path / "o").exists()


def test_odd_path_files_are_one_line_naming_the_file(tmp_path, capsys):
    fifo = tmp_path / "fifo.json"
    os.mkfifo(fifo)  # opening it for reading would wait for a writer for ever
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--path", fifo, "--out", tmp_path / "o")
    assert_one_line(code, err, "is not a regular file")
    big = tmp_path / "big.json"
    big.write_text(json.dumps(LeaderPath.load("test").to_json()).replace('"yaw": 0.0', '"yaw": ' + "9" * 5001))
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--path", big, "--out", tmp_path / "o")
    assert_one_line(code, err, f"path file {str(big)!r} is not valid JSON")
    text = _path_file(tmp_path, start={"position": ["1", 0, 7]})
    code, _, err = run(capsys, "simulate", *QUICK_SIM, "--path", text, "--out", tmp_path / "o")
    assert_one_line(code, err, f"{text}: start position x must be a number")


def test_output_to_a_full_stdout_and_no_command(tmp_path):
    proc = subprocess.run(
        f"{sys.executable} -m jaxflock models > /dev/full", shell=True, capture_output=True, text=True, env=ENV
    )
    assert_one_line(proc.returncode, proc.stderr, "standard output")
    proc = _console()
    assert_one_line(proc.returncode, proc.stderr, "no command given")


def test_results_are_not_written_into_a_run_or_a_model(trained_run, tmp_path, capsys):
    # second round: `simulate --policy RUN --out RUN` mixed summary.json into the training run
    from jaxflock.learning.shipped import MODELS_DIR

    run_dir = _copy_run(trained_run, tmp_path)
    before = listing(run_dir)
    code, _, err = run(capsys, "simulate", "--policy", run_dir, *QUICK_SIM, "--out", run_dir)
    assert_one_line(code, err, "is a training run directory")
    assert listing(run_dir) == before
    model = tmp_path / "model"
    shutil.copytree(os.path.join(MODELS_DIR, "weights_small"), model)
    code, _, err = run(capsys, "evaluate", str(model), "--scenes", "2", "--steps", "20", "--out", model)
    assert_one_line(code, err, "is a model directory")
