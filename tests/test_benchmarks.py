"""The benchmark scripts run and write what they promise (no speed asserted here:
speed is measured by the scripts themselves, not by tests)."""

import json
import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_script(name, out):
    env = dict(os.environ, TF_CPP_MIN_LOG_LEVEL="3")
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", name), "--smoke", "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


def test_step_cost_smoke(tmp_path):
    result = run_script("step_cost.py", tmp_path / "step_cost.json")
    assert result["machine"]["cores"] >= 1 and result["mode"] == "smoke"
    for row in result["envs_obstacles"] + result["approaches"] + result["drones"]:
        assert {"approach", "envs", "drones", "obstacles", "ns_per_drone_update"} <= set(row)
        assert row["ns_per_drone_update"] > 0
    assert {r["approach"] for r in result["approaches"]} == {"boids", "vector2"}
    assert any(r["neighbours"].startswith("list") for r in result["drones"])
    assert result["pybullet"][0]["ns_per_drone_update"] > 0 and result["ratios"]


def test_train_throughput_smoke(tmp_path):
    result = run_script("train_throughput.py", tmp_path / "train_throughput.json")
    (row,) = result["rows"]
    assert row["approach"] == "vector2" and row["drone_steps_per_s"] > 0 and row["envs"] == 8
