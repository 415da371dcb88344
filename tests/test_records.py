"""A record never says something other than what ran, and a refused run
leaves nothing behind (issue 34, classes 7 and 8)."""

import json

from jaxflock import cli

TINY = [
    "--approach",
    "vector2",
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
    "16,16",
    "--quiet",
]
PER_ITERATION = 2 * 5 * 4 * 29


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    _, err = capsys.readouterr()
    lines = [line for line in err.strip().splitlines() if line.strip()]
    return code, lines


def test_resume_with_fewer_steps_than_done_is_refused_and_the_record_kept(tmp_path, capsys):
    out = tmp_path / "run"
    code, err = run(capsys, "train", *TINY, "--steps", 2 * PER_ITERATION, "--out", out)
    assert code == 0, err
    before = (out / "config.json").read_text()
    code, err = run(capsys, "train", *TINY, "--steps", 100, "--resume", "--out", out)
    assert code == 2 and len(err) == 1 and "adds none" in err[0] and f"{2 * PER_ITERATION:,}" in err[0], err
    assert (out / "config.json").read_text() == before  # still says what ran
    assert json.loads(before)["num_timesteps"] == 2 * PER_ITERATION


def test_the_sgd_kernel_is_refused_where_it_would_not_run(tmp_path, capsys, monkeypatch):
    from jaxflock.native import mlp_kernel

    monkeypatch.setattr(mlp_kernel, "available", lambda: True)  # a machine with a compiler
    flags = [a if a != "16,16" else "20,20" for a in TINY]
    code, err = run(capsys, "train", *flags, "--steps", 100, "--sgd-kernel", "--out", tmp_path / "w20")
    assert code == 2 and len(err) == 1 and "multiples of 16" in err[0] and "(20, 20)" in err[0], err
    assert not (tmp_path / "w20").exists()
    central = [a if a != "vector2" else "central" for a in TINY]
    code, err = run(capsys, "train", *central, "--steps", 100, "--sgd-kernel", "--out", tmp_path / "c")
    assert code == 2 and len(err) == 1 and "brax's own ppo.train" in err[0], err


def test_a_refused_run_leaves_no_directories_behind(tmp_path, capsys):
    target = tmp_path / "p" / "q" / "run"
    # synchronous box contacts have no kernel (the paper's sequential rules have one)
    rules = "contacts=boxes,removal=one-sided"
    code, err = run(capsys, "train", *TINY, "--rules", rules, "--step-kernel", "--steps", 100, "--out", target)
    assert code == 2 and len(err) == 1 and "step kernels" in err[0], err
    assert not (tmp_path / "p").exists()


def test_resume_of_a_missing_directory_says_so_and_makes_none(tmp_path, capsys):
    target = tmp_path / "new" / "p" / "x"
    code, err = run(capsys, "train", *TINY, "--steps", 100, "--resume", "--out", target)
    assert code == 2 and len(err) == 1 and "does not exist" in err[0], err
    assert not (tmp_path / "new").exists()


def test_a_statistical_replay_of_one_scene_is_refused(tmp_path, capsys):
    # one scene has no interval: the check used to print identical numbers, then "DISAGREE"
    import pytest

    from jaxflock import BoidsPolicy
    from jaxflock.parity.compare import replay_statistical
    from jaxflock.results.evaluation import Suite

    code, err = run(capsys, "replay", "--scenes", 1, "--steps", 10, "--out", tmp_path / "r")
    assert code == 2 and len(err) == 1 and "--scenes" in err[0] and "1" in err[0], err
    assert not (tmp_path / "r").exists()
    with pytest.raises(ValueError, match="at least 2 random scenes.*got 1"):
        replay_statistical(Suite.named("test", scenes=1, n_drones=6), BoidsPolicy.option(2), steps=5)
