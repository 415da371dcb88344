"""The command line as a user runs it."""

import json
import os
import subprocess
import sys

import pytest

from jaxflock import cli

SMALL = ["--obstacles", "250", "--drones", "8", "--steps", "300", "--quiet"]


def run(capsys, *argv):
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_simulate_writes_summary_series_and_plots(tmp_path, capsys):
    code, out, err = run(capsys, "simulate", *SMALL, "--option", "3", "--out", str(tmp_path))
    assert code == 0, err
    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in (
        "approach",
        "n_drones",
        "obstacles",
        "path",
        "steps",
        "alive_end",
        "update_ms",
        "mean_leader_distance",
        "collisions",
    ):
        assert key in summary, key
    assert summary["n_drones"] == 8 and summary["obstacles"] == 250 and summary["steps"] <= 300
    assert set(summary["collisions"]) == {"floor", "obstacle", "drone"}
    series = json.loads((tmp_path / "series.json").read_text())
    assert len(series["alive"]) == len(series["update_ms"]) == len(series["leader_distance"]) == 300
    assert "chunk" in series["timing"]
    for png in ("alive.png", "update_time.png", "leader_distance.png"):
        assert (tmp_path / png).stat().st_size > 1000
    assert "drones alive at end" in out and "mean leader distance" in out


def test_simulate_many_envs_reports_mean_and_std(tmp_path, capsys):
    code, out, err = run(capsys, "simulate", *SMALL, "--envs", "3", "--out", str(tmp_path), "--no-plots")
    assert code == 0, err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["envs"] == 3 and summary["layout"] == "random"
    assert "alive_end_std" in summary and len(summary["per_env"]) == 3
    assert summary["alive_end"] == pytest.approx(sum(e["alive_end"] for e in summary["per_env"]) / 3)
    assert "+-" in out


def test_custom_weights_and_path_file(tmp_path, capsys):
    from jaxflock.sim.paths import LeaderPath

    f = tmp_path / "p.json"
    LeaderPath([4] * 50 + [0] * 50, [0, 0, 8], name="mine").save(f)
    code, out, err = run(
        capsys,
        "simulate",
        "--obstacles",
        "0",
        "--drones",
        "4",
        "--path",
        str(f),
        "--quiet",
        "--weights",
        "0.4,0.8,0.2,0.5,0.6",
        "--out",
        str(tmp_path / "o"),
        "--no-plots",
    )
    assert code == 0, err
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["path"] == "mine" and summary["steps"] == 100 and summary["weights"] == [0.4, 0.8, 0.2, 0.5, 0.6]


def _bad_path_files(tmp_path):
    code7 = tmp_path / "code7.json"
    code7.write_text(json.dumps({"start": {"position": [0, 0, 5]}, "codes": "0070"}))
    nostart = tmp_path / "nostart.json"
    nostart.write_text(json.dumps({"codes": "000"}))
    return str(code7), str(nostart)


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--obstacles", "-5"], "'-5'"),
        (["--obstacles", "2.5"], "'2.5'"),
        (["--option", "7"], "'7'"),
        (["--approach", "foo"], "'foo'"),
        (["--path", "nope"], "'nope'"),
        (["--drones", "1"], "'1'"),
        (["--weights", "nan,1,1,1,1"], "nan"),
        (["--weights", "0.4,-0.8,0.2,0.5,0.6"], "-0.8"),
        (["--speed", "0"], "speed"),
        (["--radius", "-2"], "radius"),
        (["--envs", "0"], "'0'"),
    ],
)
def test_bad_input_is_one_line_naming_the_value(tmp_path, capsys, args, needle):
    code, out, err = run(capsys, "simulate", *args, "--out", str(tmp_path), "--quiet")
    assert code == 2
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert "Traceback" not in err
    assert needle in lines[-1], err
    assert len([line for line in lines if "error" in line]) == 1


def test_bad_path_files_are_named(tmp_path, capsys):
    code7, nostart = _bad_path_files(tmp_path)
    code, _, err = run(capsys, "simulate", "--path", code7, "--out", str(tmp_path), "--quiet")
    assert code == 2 and "'7' at step 2" in err and "Traceback" not in err
    code, _, err = run(capsys, "simulate", "--path", nostart, "--out", str(tmp_path), "--quiet")
    assert code == 2 and "no start pose" in err


def test_python_dash_m_entry_point(tmp_path):
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxflock",
            "simulate",
            "--obstacles",
            "0",
            "--drones",
            "3",
            "--steps",
            "50",
            "--no-plots",
            "--quiet",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "summary.json").exists()
    bad = subprocess.run(
        [sys.executable, "-m", "jaxflock", "simulate", "--option", "9"],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    assert bad.returncode == 2 and "'9'" in bad.stderr


# ------------------------------------------------------------------ evaluate
EVAL_SMALL = ["--obstacles", "250", "--drones", "8", "--steps", "200", "--scenes", "3", "--quiet"]


def test_evaluate_writes_the_json_keys_and_plots(tmp_path, capsys):
    out = tmp_path / "ev"
    code, stdout, err = run(
        capsys,
        "evaluate",
        "boids:1",
        "weights:0.4,0.8,0.2,0.5,0.6",
        "--baseline",
        "boids:4",
        *EVAL_SMALL,
        "--out",
        str(out),
    )
    assert code == 0, err
    result = json.loads((out / "evaluation.json").read_text())
    assert set(result) >= {"suite", "scenes", "policies"} and result["scenes"] == 3
    names = [p["name"] for p in result["policies"]]
    assert names == ["boids:4", "boids:1", "weights:0.4,0.8,0.2,0.5,0.6"]  # the baseline is added
    for p in result["policies"]:
        assert set(p["reference"]) == {"alive_end", "mean_leader_distance", "steps", "collisions"}
        assert set(p["random"]["alive_end"]) >= {"mean", "ci_low", "ci_high"}
        assert len(p["per_scene"]) == 4 and p["per_scene"][0]["scene"] == "reference"
    assert result["policies"][0]["paired_vs_baseline"] is None
    paired = result["policies"][1]["paired_vs_baseline"]
    assert paired["baseline"] == "boids:4" and set(paired["alive_end"]) >= {"mean", "ci_low", "ci_high"}
    # the fixed weights equal to option 4 tie with it on every scene
    tie = result["policies"][2]["paired_vs_baseline"]["alive_end"]
    assert tie["mean"] == 0 and tie["ci_low"] == 0 and tie["ci_high"] == 0
    for png in ("survivors.png", "leader_distance.png", "survivors_per_scene.png"):
        assert (out / png).stat().st_size > 1000
    assert "boids:1" in stdout and "paired vs boids:4" in stdout and "random-3" in stdout
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left behind
    mask = os.umask(0)
    os.umask(mask)
    assert (out.stat().st_mode & 0o777) == 0o777 & ~mask  # the usual mode, not the staging dir's 0700


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["boids:9"], "'boids:9'"),
        (["boids:1", "--scenes", "0"], "'0'"),
        (["boids:1", "--baseline", "oops"], "'oops'"),
        (["boids:1", "--suite", "train"], "'train'"),
        (["not_a_run_dir_made_here"], "'not_a_run_dir_made_here'"),
    ],
)
def test_evaluate_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, argv, needle):
    out = tmp_path / "never"
    code, _, err = run(capsys, "evaluate", *argv, "--out", str(out), "--quiet")
    assert code == 2 and "Traceback" not in err
    assert needle in err.strip().splitlines()[-1], err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_evaluate_refuses_a_directory_that_is_not_a_run_and_a_bad_path_file(tmp_path, capsys):
    empty = tmp_path / "empty_run"
    empty.mkdir()
    out = tmp_path / "never"
    code, _, err = run(capsys, "evaluate", str(empty), "--out", str(out), "--quiet")
    assert code == 2 and "is not a training run" in err and str(empty) in err and not out.exists()
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    code, _, err = run(capsys, "evaluate", "boids:4", "--path", str(bad), "--out", str(out), "--quiet")
    assert code == 2 and "not valid JSON" in err and str(bad) in err and not out.exists()


# -------------------------------------------------------------- replay modes
def test_replay_resync_and_statistical_from_the_cli(tmp_path, capsys):
    code, stdout, err = run(
        capsys,
        "replay",
        "--option",
        "2",
        "--obstacles",
        "250",
        "--steps",
        "250",
        "--resync",
        "100",
        "--quiet",
        "--out",
        str(tmp_path / "w"),
    )
    assert code == 0, err
    rep = json.loads((tmp_path / "w" / "parity_report.json").read_text())
    assert rep["windows"] == 3 and rep["windows_agree"] == 3 and rep["precision"] == "float64"
    assert [w["steps"] for w in rep["per_window"]] == [100, 100, 50] and rep["tolerance"] == 1e-6
    assert "3 of 3 windows agree" in stdout
    code, stdout, err = run(
        capsys,
        "replay",
        "--option",
        "4",
        "--drones",
        "8",
        "--obstacles",
        "250",
        "--steps",
        "150",
        "--scenes",
        "2",
        "--quiet",
        "--out",
        str(tmp_path / "s"),
    )
    assert code in (0, 1), err
    rep = json.loads((tmp_path / "s" / "parity_report.json").read_text())
    assert rep["scenes"] == 2 and rep["precision_jax"] == "float32"
    assert set(rep["paired_jax_minus_pybullet"]) == {"alive_end", "mean_leader_distance"}
    assert code == (0 if rep["agree"] else 1)
    code, _, err = run(capsys, "replay", "--resync", "100", "--scenes", "2", "--out", str(tmp_path / "x"))
    assert code == 2 and "not allowed with" in err


@pytest.mark.parametrize(
    "command", [None, "simulate", "evaluate", "replay", "record", "train", "models", "layouts", "make-paths"]
)
def test_help_of_every_command_prints(capsys, command):
    code = cli.main(([command] if command else []) + ["--help"])
    out, err = capsys.readouterr()
    assert code == 0 and "usage:" in out and "Traceback" not in err
