"""The benchmark scripts run and write what they promise (no speed asserted here:
speed is measured by the scripts themselves, not by tests)."""

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_script(name, out, *extra):
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", name), "--smoke", "--out", str(out), *extra],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


def test_step_cost_smoke(tmp_path):
    # the baseline path on the checked-out commit: the same code timed twice in one round-robin
    result = run_script("step_cost.py", tmp_path / "step_cost.json", "--baseline", "HEAD")
    assert result["machine"]["cores"] >= 1 and result["mode"] == "smoke"
    for row in result["envs_obstacles"] + result["approaches"] + result["drones"]:
        assert {"approach", "envs", "drones", "obstacles", "ns_per_drone_update"} <= set(row)
        assert row["ns_per_drone_update"] > 0
    assert {(r["approach"], r["code"] == "this tree") for r in result["approaches"]} == {
        ("boids", True),
        ("vector2", True),
        ("boids", False),
    }
    assert len(result["baseline_commit"]) == 40
    # the rule sets beside the default, one round-robin per environment count
    assert {r["rules"] for r in result["rules"]} == {
        "default",
        "contacts=boxes,removal=one-sided",
        "update=sequential",
        "paper",
    }
    assert all(r["ratio_to_default_rules"] == 1.0 for r in result["rules"] if r["rules"] == "default")
    assert {r["kernel"] for r in result["ceiling"]} == {"fma", "matmul", "stream"}
    assert all(r["rate"] > 0 for r in result["ceiling"])
    for row in result["approaches"]:  # a floor below the measured time, from the counted work
        assert 0 < row["fraction_of_ceiling"] < 1 and row["floor_ns"] > 0
    mine = {r["approach"]: r for r in result["approaches"] if r["code"] == "this tree"}
    assert mine["vector2"]["policy_flops"] > 0 and mine["boids"]["policy_flops"] == 0
    assert mine["boids"]["ratio_to_baseline"] > 0
    from jaxflock.native import step_kernel

    if step_kernel.available() or os.environ.get("CI"):  # the kernel's rows, timed in the same round-robin
        kernel = [r for r in result["approaches"] if r["code"] == "this tree + step kernel"]
        assert [r["approach"] for r in kernel] == ["boids"] and kernel[0]["ratio_to_xla_step"] > 0
    assert any(r["neighbours"].startswith("list") for r in result["drones"])
    # the swarm-size ratio of the baseline too, timed in the same round-robin
    assert {r["drones"] for r in result["drones"] if r["code"] != "this tree"} == {30, 200}
    assert result["targets"]["drones 200: ratio / baseline's ratio <= 1 (same run)"] > 0
    assert result["pybullet"][0]["ns_per_drone_update"] > 0 and result["ratios"]


def test_train_throughput_smoke(tmp_path):
    from jaxflock.native import mlp_kernel, step_kernel

    kernels = step_kernel.available() and mlp_kernel.available()
    result = run_script("train_throughput.py", tmp_path / "train_throughput.json")
    rows = result["rows"]
    # the kernels' row beside the default one where they build (CI has a compiler)
    assert [r["kernels"] for r in rows] == ([False, True] if kernels or os.environ.get("CI") else [False])
    for row in rows:
        assert row["approach"] == "vector2" and row["drone_steps_per_s"] > 0 and row["envs"] == 8


def test_profile_step_smoke(tmp_path):
    result = run_script("profile_step.py", tmp_path / "profile.json")
    assert result["what"] == "rollout chunk" and result["wall_ms_per_call"] > 0
    top = result["top"]
    assert len(top) >= 5 and all(r["ms_per_call"] > 0 for r in top)
    # the runtime's events are XLA's fusions, with the shapes the optimised HLO gives them
    assert any("fusion" in r["name"] and r.get("shape", "").startswith(("f32[8,30", "pred[8,30")) for r in top)


def _agreement_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "step_kernel_agreement", os.path.join(ROOT, "benchmarks", "step_kernel_agreement.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _agrees_over_a_short_flight(result) -> bool:
    """Over 200 steps the kernel flies the same flock as the JAX step, to rounding:
    the same survivors on every scene and the mean paired leader-distance difference
    within 1e-3 (measured: 1.3e-4 and 6e-6 with the drones in the avoidance vector,
    which parts rounding sooner; identical on every scene with obstacles only)."""
    for row in result["policies"]:
        alive, dist = row["alive_end"]["kernel_minus_default"], row["mean_leader_distance"]["kernel_minus_default"]
        if alive["identical_scenes"] != alive["scenes"] or abs(dist["mean"]) > 1e-3:
            return False
    return True


def test_step_kernel_agreement_smoke(tmp_path, monkeypatch):
    from jaxflock.native import step_kernel

    if not step_kernel.available() and not os.environ.get("CI"):
        pytest.skip("no C++ compiler on this machine")
    result = run_script("step_kernel_agreement.py", tmp_path / "agreement.json")
    assert [row["policy"] for row in result["policies"]] == ["boids:4", "vector2_small"]
    # the kernel really ran: recorded as asked for, and its custom call is in the compiled step
    assert result["step_kernel"] == {"default": False, "kernel": True}
    assert all(result["kernel_in_program"].values())
    for row in result["policies"]:
        for metric in ("alive_end", "mean_leader_distance"):
            diff = row[metric]["kernel_minus_default"]
            assert diff["scenes"] == 2
            assert abs(row[metric]["kernel_mean"] - row[metric]["default_mean"] - diff["mean"]) < 1e-9
    assert _agrees_over_a_short_flight(result)

    # and the same check fails for a wrong kernel: principle vectors 10 % too long
    module = _agreement_module()
    real = step_kernel._kernel

    def perturbed(*args, **kwargs):
        kinds, principles = real(*args, **kwargs)
        return kinds, principles * 1.1

    monkeypatch.setattr(step_kernel, "_kernel", perturbed)
    wrong = module.compare(["boids:4"], scenes=2, steps=200)
    assert all(wrong["kernel_in_program"].values())
    assert not _agrees_over_a_short_flight(wrong)


def test_peer_variants_pair_only_with_sb3_runs_of_the_same_cpu(tmp_path, monkeypatch):
    """The variants' table pairs a variant with the SB3 runs recorded on its own CPU
    (XLA compiles for the host: another CPU is another draw), prefers the SB3 rerun,
    and pairs nothing across CPUs. Synthetic results, paired differences by hand."""
    monkeypatch.syspath_prepend(os.path.join(ROOT, "benchmarks"))
    import peer_trainer

    def point(scores):
        return {"drone_steps": 1, "seconds": 1.0, "scores": scores, "alive": [1.0], "distance": [1.0]}

    def write(name, cpu, runs, variant=None):
        data = {"machine": {"cpu": cpu}, "curve": [{"score_mean": 0.0, "alive_mean": 0.0, "distance_mean": 0.0}]}
        if variant is None:
            data["raw"] = {"sb3": [[point(s)] for s in runs]}
        else:
            data.update(variant=variant, raw=[[point(s)] for s in runs])
        (tmp_path / name).write_text(json.dumps(data))

    write("peer_trainer.json", "Intel(R) Xeon(R) Processor", [[1.0, 2.0]])
    write("peer_trainer_sb3_again.json", "AMD EPYC", [[10.0, 10.0]], variant="sb3_again")
    write("peer_trainer_a.json", "AMD EPYC", [[13.0, 11.0]], variant="a")  # +3, +1 against the rerun
    write("peer_trainer_b.json", "Intel(R) Xeon(R) Processor", [[2.0, 2.0]], variant="b")  # +1, 0
    write("peer_trainer_c.json", "Some other CPU", [[5.0, 5.0]], variant="c")
    rows = {
        line.split("|")[1].strip(): line.split("|") for line in peer_trainer.variant_table(str(tmp_path)).splitlines()
    }
    assert rows["`a`"][2].strip() == "AMD" and rows["`a`"][6].strip().startswith("+2.00")
    assert rows["`b`"][2].strip() == "Intel" and rows["`b`"][6].strip().startswith("+0.50")
    assert rows["`c`"][6].strip() == "-" and rows["`sb3_again`"][6].strip() == "-"


def test_a_variant_of_todays_default_pairs_with_that_defaults_sb3_runs_seed_by_seed(tmp_path, monkeypatch):
    """A variant of today's default (``base: default``, amended rules) pairs with
    peer_trainer.json's SB3 runs, not with the rerun made under the old rules, and
    its 3 seeds with SB3's first 3 of 5. Synthetic results, differences by hand."""
    monkeypatch.syspath_prepend(os.path.join(ROOT, "benchmarks"))
    import peer_trainer

    def point(score):
        return [{"drone_steps": 1, "seconds": 1.0, "scores": [score], "alive": [1.0], "distance": [1.0]}]

    cpu = {"machine": {"cpu": "AMD EPYC"}}
    (tmp_path / "peer_trainer.json").write_text(
        json.dumps({**cpu, "raw": {"sb3": [point(s) for s in (1, 2, 3, 50, 90)]}})
    )
    (tmp_path / "peer_trainer_sb3_again.json").write_text(
        json.dumps({**cpu, "variant": "sb3_again", "raw": [point(10.0)] * 3})
    )
    variant = {**cpu, "variant": "v", "base": "default", "raw": [point(s) for s in (2.0, 4.0, 6.0)]}
    got = peer_trainer.pair_with_same_cpu(variant, str(tmp_path))
    assert got["paired_with"] == "peer_trainer.json"
    assert got["paired_variant_minus_sb3_at_each_point"][0]["mean"] == pytest.approx(2.0)  # (1 + 2 + 3) / 3
    old = peer_trainer.pair_with_same_cpu(dict(variant, base="before_2026_12_22"), str(tmp_path))
    assert old["paired_with"] == "peer_trainer_sb3_again.json"
