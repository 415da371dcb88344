"""Experiment files, model selection, exported and shipped models."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

import jaxflock
from jaxflock import cli
from jaxflock.learning import checkpoint, shipped
from jaxflock.learning.ppo import PPOConfig
from jaxflock.results.experiment import Experiment, choose, load_experiment, run_experiment, selection_score

HERE = os.path.dirname(os.path.abspath(__file__))
EXPERIMENTS = os.path.join(HERE, "..", "experiments")

TINY_TOML = """
name = "tiny"
[train]
approach = "weights"
training_set = "small"
num_timesteps = {steps}
num_envs = 2
batch_size = 2
num_minibatches = 2
unroll_length = 5
episode_length = 50
n_drones = 6
policy_hidden_layer_sizes = [8, 8]
value_hidden_layer_sizes = [8, 8]
seed = 3
[selection]
candidates = 2
validation_scenes = 2
validation_steps = 40
checkpoint_every = 1
"""
PER_ITERATION = 2 * 5 * 2 * 5  # unrolls x unroll length x envs x members


def write(tmp_path, text, name="tiny.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# ------------------------------------------------------------ experiment files
@pytest.mark.parametrize(
    "text, needle",
    [
        ("[train]\napproach = 'weights'\nnum_envz = 4\n", "num_envz"),
        ("[train]\napproach = 'weights'\n[selection]\ncandidatez = 2\n", "candidatez"),
        ("[train]\napproach = 'weights'\nnum_envs = 0\n", "num_envs must be a positive integer"),
        ("[train]\napproach = 'central'\n[selection]\ncandidates = 3\n", "candidates = 1"),
        ("[train]\napproach = 'weights'\n[selection]\ncandidates = 0\n", "selection.candidates"),
        ("[trian]\napproach = 'weights'\n", "trian"),
        ("[train]\nlearning_rate = 1e-3\n", "at least 'approach'"),
        ("[train\napproach = 'weights'\n", "not valid TOML"),
    ],
)
def test_bad_experiment_files_name_the_file_and_the_key(tmp_path, text, needle):
    path = write(tmp_path, text)
    with pytest.raises(ValueError, match=needle) as err:
        load_experiment(path)
    assert path in str(err.value)


def test_missing_experiment_file_is_named(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_experiment(str(tmp_path / "nope.toml"))


def test_every_shipped_model_has_an_experiment_file():
    for name in shipped.SHIPPED_NAMES:
        exp = load_experiment(os.path.join(EXPERIMENTS, f"{name}.toml"))
        approach, training_set = name.rsplit("_", 1)
        assert (exp.name, exp.ppo.approach.name, exp.ppo.training_set) == (name, approach, training_set)


def test_segments_end_on_checkpoint_boundaries():
    # 108 iterations, 4 candidates, 10 per scan: ends 27 -> 20, 54 -> 50, 81 -> 80, and the last 108
    cfg = PPOConfig(approach="weights", num_envs=64, batch_size=64, num_minibatches=4)
    cfg = PPOConfig.from_json({**cfg.to_json(), "num_timesteps": 108 * cfg.drone_steps_per_iteration})
    exp = Experiment(name="x", ppo=cfg, candidates=4, checkpoint_every=10)
    assert [s // cfg.drone_steps_per_iteration for s in exp.segment_steps()] == [20, 50, 80, 108]
    one = Experiment(name="x", ppo=cfg, candidates=1)
    assert one.segment_steps() == [108 * cfg.drone_steps_per_iteration]


def test_selection_score_by_hand():
    assert selection_score(20.0, 5.0) == 20.0  # within 8 units: survivors alone
    assert selection_score(20.0, 12.5) == 15.5  # 4.5 units beyond 8 cost 4.5 drones
    assert selection_score(3.0, 8.0) == 3.0


def test_a_tie_goes_to_the_closer_candidate_then_the_later():
    def row(steps, alive, dist):
        return {"drone_steps": steps, "score": selection_score(alive, dist), "mean_leader_distance": {"mean": dist}}

    # hybrid_small's four candidates of 2026-12-20: 30 of 30 each, the score blind below 8 units
    rows = [row(5.9e6, 30.0, 5.70), row(11.9e6, 30.0, 4.91), row(17.8e6, 30.0, 5.42), row(24.1e6, 30.0, 7.60)]
    assert choose(rows) == 1
    # a better score wins however far; equal score and distance: the later candidate
    assert choose([row(1, 29.0, 3.0), row(2, 30.0, 7.9)]) == 1
    assert choose([row(1, 30.0, 4.0), row(2, 30.0, 4.0)]) == 1
    # no distance measured ranks last among equal scores
    assert choose([row(1, 5.0, 3.0), row(2, 5.0, 3.0) | {"mean_leader_distance": {"mean": None}}]) == 0


# ---------------------------------------------------- reproducing a model bit for bit
def _arrays(model_dir):
    with np.load(os.path.join(model_dir, shipped.PARAMS_FILE)) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.slow  # minutes: the full suite's, not the fast lane's
def test_a_model_reproduces_bit_for_bit_from_its_file_and_seed(tmp_path):
    cfg_file = write(tmp_path, TINY_TOML.format(steps=4 * PER_ITERATION))
    exp = load_experiment(cfg_file)
    assert exp.segment_steps() == [2 * PER_ITERATION, 4 * PER_ITERATION]
    records = []
    for k in (1, 2):
        records.append(
            run_experiment(
                exp, str(tmp_path / f"runs{k}"), str(tmp_path / f"models{k}"), str(tmp_path / f"results{k}"), quiet=True
            )
        )
    a, b = _arrays(tmp_path / "models1" / "tiny"), _arrays(tmp_path / "models2" / "tiny")
    assert a.keys() == b.keys() and len(a) > 4
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert records[0]["validation"]["candidates"] == records[1]["validation"]["candidates"]
    # the export is the chosen candidate, which is the run's checkpoint at that point
    chosen = records[0]["chosen"]["drone_steps"]
    assert chosen in exp.segment_steps()
    cand = _arrays(tmp_path / "runs1" / "tiny" / "candidates" / str(chosen))
    for key in a:
        np.testing.assert_array_equal(a[key], cand[key])
    last = checkpoint.load_policy(str(tmp_path / "runs1" / "tiny" / "run"))
    final = shipped.load(str(tmp_path / "runs1" / "tiny" / "candidates" / str(4 * PER_ITERATION)))
    obs = jax.random.normal(jax.random.PRNGKey(1), (6, 16))
    np.testing.assert_array_equal(np.asarray(last.act(obs, None)), np.asarray(final.act(obs, None)))
    # and its evaluation reproduces too
    ev = [
        jaxflock.evaluate(
            [("m", shipped.load(str(tmp_path / f"models{k}" / "tiny")))],
            jaxflock.Suite.named("validation", scenes=2, n_drones=6),
            steps=40,
        ).to_json()
        for k in (1, 2)
    ]
    assert ev[0]["policies"][0]["per_scene"] == ev[1]["policies"][0]["per_scene"]
    saved = json.loads((tmp_path / "results1" / "tiny.json").read_text())
    assert saved["chosen"] == records[0]["chosen"]
    assert (tmp_path / "results1" / "tiny_metrics.csv").exists()
    # a rerun finds its candidates and trains nothing more
    again = run_experiment(exp, str(tmp_path / "runs1"), str(tmp_path / "models3"), None, quiet=True)
    assert again["validation"]["candidates"] == records[0]["validation"]["candidates"]


def test_the_hybrid_recipe_reproduces_bit_for_bit_on_a_short_run(tmp_path):
    """experiments/hybrid_small.toml, cut to two iterations of four swarms: the same
    file and seed give the same exported network twice."""
    exp = load_experiment(os.path.join(EXPERIMENTS, "hybrid_small.toml"))
    assert exp.ppo.approach.name == "hybrid" and exp.ppo.seed == 0
    short = dataclasses.replace(
        exp,
        ppo=dataclasses.replace(exp.ppo, num_envs=4, batch_size=4, num_minibatches=2, num_timesteps=1),
        candidates=1,
        validation_scenes=1,
        validation_steps=30,
    )
    for k in (1, 2):
        run_experiment(short, str(tmp_path / f"runs{k}"), str(tmp_path / f"models{k}"), None, quiet=True)
    a, b = _arrays(tmp_path / "models1" / "hybrid_small"), _arrays(tmp_path / "models2" / "hybrid_small")
    assert a.keys() == b.keys() and len(a) > 4
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_a_run_directory_of_another_experiment_is_refused(tmp_path):
    exp = load_experiment(write(tmp_path, TINY_TOML.format(steps=PER_ITERATION)))
    run_experiment(exp, str(tmp_path / "runs"), str(tmp_path / "models"), None, quiet=True)
    other = load_experiment(
        write(tmp_path, TINY_TOML.format(steps=PER_ITERATION).replace("seed = 3", "seed = 4"), "other.toml")
    )
    other = Experiment(
        name="tiny", ppo=other.ppo, candidates=2, validation_scenes=2, validation_steps=40, checkpoint_every=1
    )
    with pytest.raises(ValueError, match="another run"):
        run_experiment(other, str(tmp_path / "runs"), str(tmp_path / "models"), None, quiet=True)


def test_train_takes_an_experiment_file_and_flags_override_it(tmp_path, capsys):
    cfg_file = write(tmp_path, TINY_TOML.format(steps=10**9))
    out = tmp_path / "run"
    code, _, err = run(capsys, "train", "--config", cfg_file, "--steps", PER_ITERATION, "--out", out, "--quiet")
    assert code == 0, err
    saved = json.loads((out / "config.json").read_text())
    assert saved["num_timesteps"] == PER_ITERATION and saved["seed"] == 3 and saved["n_drones"] == 6
    assert saved["policy_hidden_layer_sizes"] == [8, 8]
    code, _, err = run(capsys, "train", "--out", out, "--quiet")
    assert code == 2 and "--approach" in err and "Traceback" not in err
    code, _, err = run(capsys, "train", "--config", str(tmp_path / "missing.toml"), "--out", out)
    assert code == 2 and "does not exist" in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------- exported models
def test_export_round_trip_and_corruption(tmp_path):
    exp = load_experiment(write(tmp_path, TINY_TOML.format(steps=PER_ITERATION)))
    from jaxflock.learning.run import config_json, train

    train(exp.ppo, str(tmp_path / "run"), quiet=True)
    pol = checkpoint.load_policy(str(tmp_path / "run"))
    shipped.export(pol, config_json(exp.ppo), str(tmp_path / "m"), meta={"note": "x"})
    back = jaxflock.load_policy(str(tmp_path / "m"))
    obs = jax.random.normal(jax.random.PRNGKey(2), (6, 16))
    np.testing.assert_array_equal(np.asarray(back.act(obs, None)), np.asarray(pol.act(obs, None)))
    assert shipped.read_meta(str(tmp_path / "m"))["note"] == "x"
    params = tmp_path / "m" / shipped.PARAMS_FILE
    params.write_bytes(params.read_bytes()[:100])
    with pytest.raises(checkpoint.CheckpointError, match="unreadable"):
        jaxflock.load_policy(str(tmp_path / "m"))
    with pytest.raises(ValueError, match="shipped models"):
        jaxflock.load_policy("weights_tiny_no_such_model")


# --------------------------------------------------------------- shipped models
def test_all_shipped_models_ship_small_and_load_by_name():
    names = jaxflock.shipped_models()
    assert names == list(shipped.SHIPPED_NAMES) and len(shipped.MODEL_NAMES) == 15
    total = sum(
        os.path.getsize(os.path.join(shipped.MODELS_DIR, n, f))
        for n in names
        for f in os.listdir(os.path.join(shipped.MODELS_DIR, n))
    )
    assert total <= 10 * 2**20
    for name in names:
        pol = jaxflock.load_policy(name)
        meta = shipped.read_meta(os.path.join(shipped.MODELS_DIR, name))
        approach, training_set = name.rsplit("_", 1)
        assert pol.approach.name == approach and meta["config"]["training_set"] == training_set
        assert meta["selected_by"].startswith("validation suite")
        assert meta["drone_steps"] in [
            c["drone_steps"]
            for c in json.load(open(os.path.join(EXPERIMENTS, "results", f"{name}.json")))["validation"]["candidates"]
        ]


def test_shipped_models_run_from_the_command_line(tmp_path, capsys):
    code, out, err = run(
        capsys,
        "simulate",
        "--policy",
        "vector1_small",
        "--obstacles",
        "100",
        "--steps",
        "30",
        "--quiet",
        "--no-plots",
        "--out",
        tmp_path / "sim",
    )
    assert code == 0, err
    summary = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert summary["steps"] == 30 and summary["approach"] == "vector1"
    code, out, err = run(
        capsys,
        "evaluate",
        "weights_small",
        "boids:4",
        "--baseline",
        "boids:4",
        "--scenes",
        "2",
        "--steps",
        "30",
        "--obstacles",
        "100",
        "--quiet",
        "--no-plots",
        "--out",
        tmp_path / "ev",
    )
    assert code == 0, err
    ev = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert [p["name"] for p in ev["policies"]] == ["weights_small", "boids:4"]
    code, _, err = run(capsys, "evaluate", "weights_tiny", "--quiet", "--out", tmp_path / "ev2")
    assert code == 2 and "weights_small" in err and "Traceback" not in err


def test_a_run_trained_past_a_new_candidate_is_refused(tmp_path):
    exp = load_experiment(write(tmp_path, TINY_TOML.format(steps=4 * PER_ITERATION)))
    run_experiment(exp, str(tmp_path / "runs"), str(tmp_path / "models"), None, quiet=True)
    # the same training with a candidate after iteration 1: the run is at iteration 4 already
    finer = Experiment(
        name="tiny", ppo=exp.ppo, candidates=4, validation_scenes=2, validation_steps=40, checkpoint_every=1
    )
    assert finer.segment_steps()[0] == PER_ITERATION
    with pytest.raises(ValueError, match="trained past"):
        run_experiment(finer, str(tmp_path / "runs"), str(tmp_path / "models"), None, quiet=True)


def test_models_command_lists_every_shipped_model(capsys):
    code, out, _ = run(capsys, "models")
    assert code == 0
    listed = [line.split()[0] for line in out.splitlines()[1:-1]]
    assert listed == jaxflock.shipped_models()


@pytest.mark.slow  # minutes: the full suite's, not the fast lane's
def test_results_page_script_runs_on_the_shipped_models(tmp_path):
    import subprocess
    import sys

    page = tmp_path / "results.md"
    proc = subprocess.run(
        [sys.executable, os.path.join(EXPERIMENTS, "make_results.py"), "--quick", "--page", str(page), "--quiet"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    text = page.read_text()
    res = json.loads((tmp_path / "results" / "results.json").read_text())
    sys.path.insert(0, EXPERIMENTS)
    import pareto

    sweep = [n for n, _ in pareto.sweep_policies()]
    assert [p["name"] for p in res["test"]["policies"]] == ["boids:1", "boids:2", "boids:3", "boids:4"] + sweep + [
        "formation"
    ] + list(shipped.SHIPPED_NAMES)
    for name in shipped.SHIPPED_NAMES:  # one row per model in its approach's table
        assert f"| {name}" in text
    assert "## Headline" in text and res["best_model"] in text
    assert res["pareto"]["front"] and set(res["pareto"]["target"]["checks"]) >= {"reference: at least 28 alive"}
    assert "## Survivors against leader distance" in text and "Issue 23's target" in text
    for fig in ("survivors_vs_obstacles.png", "paper_figures_4_7.png", "learning_curves.png", "pareto.png"):
        assert (tmp_path / "results" / fig).stat().st_size > 10_000


@pytest.mark.slow  # about two minutes: five suites of five policies
def test_the_other_suites_script_pairs_every_policy_against_formation(tmp_path):
    import subprocess
    import sys

    out, page = tmp_path / "r" / "other_suites.json", tmp_path / "other_suites.md"
    script = os.path.join(EXPERIMENTS, "other_suites.py")
    proc = subprocess.run(
        [sys.executable, script, "--quick", "--out", str(out), "--page", str(page)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(out.read_text())
    names = ["fresh_path", "obstacles_1500", "drones_60", "drones_100", "paper_rules"]
    assert [s["name"] for s in res["suites"]] == names
    assert (tmp_path / "r" / "swoop.json").exists()  # the path the page's command flies
    text = page.read_text()
    for s in res["suites"]:
        by = {p["name"]: p for p in s["policies"]}
        assert by["formation"]["paired_vs_formation"] is None
        # the paired difference, recomputed from the per-scene rows (reference scene excluded)
        for name in ("hybrid_small", "boids:4"):
            a = [r["alive_end"] for r in by[name]["per_scene"][1:]]
            b = [r["alive_end"] for r in by["formation"]["per_scene"][1:]]
            assert len(a) == s["scenes"]
            assert by[name]["paired_vs_formation"]["alive_end"]["mean"] == pytest.approx(np.mean(np.subtract(a, b)))
        assert all(r["alive_end"] <= s["n_drones"] for p in s["policies"] for r in p["per_scene"])
        assert f"## {s['name']}" in text
    # the bigger swarms were flown: the formation rule keeps more than 30 of them
    big = {p["name"]: p for p in res["suites"][3]["policies"]}["formation"]
    assert max(r["alive_end"] for r in big["per_scene"]) > 30
    assert "contacts=boxes" in res["suites"][-1]["rules"] and res["suites"][-1]["step_kernel"] is True


def test_issue_31s_conditions_by_hand():
    """pareto.against_formation on a hand-made test suite of four random scenes."""
    import sys

    sys.path.insert(0, EXPERIMENTS)
    import pareto

    def policy(name, ref_alive, alive, dist):
        scenes = [{"alive_end": ref_alive, "mean_leader_distance": 3.0}]
        scenes += [{"alive_end": a, "mean_leader_distance": d} for a, d in zip(alive, dist)]
        return {
            "name": name,
            "per_scene": scenes,
            "reference": scenes[0],
            "random": {
                "alive_end": {"mean": float(np.mean(alive))},
                "mean_leader_distance": {"mean": float(np.mean(dist))},
            },
        }

    closer = [3.0, 3.5, 3.0, 3.5]  # 1.0 and 0.5 closer than formation's 4: mean -0.75, t(3) interval [-1.21, -0.29]
    test = {
        "policies": [
            policy("formation", 30, [30] * 4, [4.0] * 4),
            policy("v", 29, [30] * 4, closer),
            policy("h", 30, [30] * 4, closer),  # the same numbers, but its approach holds the rule
            policy("mixed", 30, [30] * 4, [5.0, 3.0, 5.0, 3.0]),  # distance differences +1, -1: interval spans 0
            policy("lossy", 30, [29, 28, 29, 30], closer),  # survivors -1, -2, -1, 0: low end below -0.5
            policy("far", 28, [29] * 4, [8.5] * 4),  # 28 on the reference, but beyond 8 units
        ]
    }
    got = pareto.against_formation(
        test, {"v": "vector1", "h": "hybrid", "mixed": "vector1", "lossy": "vector1", "far": "weights"}
    )
    assert got["learning_alone"] == ["v", "mixed", "lossy"]
    assert got["pareto_vs_formation"] == ["v", "h"]
    pv = got["rows"]["v"]["paired_vs_formation"]["mean_leader_distance"]
    assert pv["mean"] == pytest.approx(-0.75)
    assert pv["ci_high"] == pytest.approx(-0.75 + 3.182446 * np.std([-1, -0.5, -1, -0.5], ddof=1) / 2, rel=1e-4)


def test_each_pareto_trial_is_its_base_recipe_with_only_its_changes():
    """experiments/pareto_trials.py: a trial's configuration differs from its
    shipped base recipe in exactly the fields it names (and the network when it
    sets a starting std), so a row of its table measures that change alone."""
    import sys

    sys.path.insert(0, EXPERIMENTS)
    try:
        import pareto_trials
    finally:
        sys.path.remove(EXPERIMENTS)
    assert len({t.name for t in pareto_trials.TRIALS}) == len(pareto_trials.TRIALS)
    for trial in pareto_trials.TRIALS:
        base = load_experiment(os.path.join(EXPERIMENTS, "trials", "bases", f"{trial.base}.toml")).to_json()
        got = trial.experiment().to_json()
        changed = {k for k in set(base["train"]) | set(got["train"]) if base["train"].get(k) != got["train"].get(k)}
        expected = {k for k, _ in trial.changes} | ({"network"} if trial.initial_std is not None else set())
        assert changed == expected, (trial.name, changed)
        if trial.initial_std is not None:
            assert got["train"]["network"] == f"mlp:silu:gaussian:std={trial.initial_std!r}"
        assert got["selection"] == base["selection"] and got["name"] == trial.name
