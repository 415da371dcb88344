"""Keyboard leader, flight recording, headless video and the replay command."""

import json

import numpy as np
import pybullet
import pytest

import jaxflock
from jaxflock import cli
from jaxflock.parity import BulletFlockEnv
from jaxflock.parity.viewer import KeyboardLeader, VideoWriter, record_flight
from jaxflock.sim.scene import Scene

DOWN, TRIGGERED, RELEASED = pybullet.KEY_IS_DOWN, pybullet.KEY_WAS_TRIGGERED, pybullet.KEY_WAS_RELEASED
L, R, U, D = pybullet.B3G_LEFT_ARROW, pybullet.B3G_RIGHT_ARROW, pybullet.B3G_UP_ARROW, pybullet.B3G_DOWN_ARROW


@pytest.mark.parametrize(
    "keys,code",
    [
        ({}, 0),
        ({L: DOWN}, 4),
        ({R: DOWN}, 2),
        ({U: DOWN}, 1),
        ({D: DOWN}, 3),
        ({L: TRIGGERED}, 4),
        ({L: RELEASED}, 0),
        ({L: DOWN, R: DOWN}, 0),
        ({U: DOWN, D: DOWN}, 0),
        ({ord("a"): DOWN}, 0),
    ],
)
def test_arrow_keys_map_to_spec_codes(keys, code):
    assert KeyboardLeader().code(keys) == code


def test_yaw_and_pitch_held_together_alternate():
    leader = KeyboardLeader()
    assert [leader.code({L: DOWN, D: DOWN}) for _ in range(4)] == [4, 3, 4, 3]


def test_record_flight_from_synthetic_events(tmp_path, capsys):
    events = [{L: DOWN}] * 10 + [{U: DOWN}] * 5 + [{}] * 3 + [{ord("q"): TRIGGERED}] + [{L: DOWN}] * 50
    flown = []
    path = record_flight(iter(events), [0.0, 0.0, 8.0], max_steps=1000, on_code=flown.append)
    np.testing.assert_array_equal(path.codes, [4] * 10 + [1] * 5 + [0] * 3)
    assert flown == list(path.codes)
    f = tmp_path / "mine.json"
    path.save(f)
    code = cli.main(
        [
            "simulate",
            "--path",
            str(f),
            "--obstacles",
            "0",
            "--drones",
            "3",
            "--quiet",
            "--no-plots",
            "--out",
            str(tmp_path / "o"),
        ]
    )
    assert code == 0
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["steps"] == 18


def test_record_stops_when_the_flight_callback_says_so():
    seen = []

    def fly(code):
        seen.append(code)
        return len(seen) < 6  # the leader "crashes" on the sixth step

    path = record_flight(iter([{R: DOWN}] * 20), [0, 0, 8], max_steps=100, on_code=fly)
    assert len(path) == 6 and list(path.codes) == [2] * 6
    assert len(record_flight(iter([{R: DOWN}] * 20), [0, 0, 8], max_steps=7)) == 7


def test_reference_bodies_are_real_pybullet_bodies():
    scene = Scene.reference(40, n_drones=6)
    with BulletFlockEnv(scene, "test") as b:
        pb = b.pb
        assert pb.getNumBodies() == 1 + 40 + 6
        for body, r in zip(b.obstacle_ids, scene.radii):
            shape = pb.getCollisionShapeData(body, -1)[0]
            assert shape[2] == pybullet.GEOM_SPHERE and shape[3][0] == pytest.approx(r)
        drone = pb.getCollisionShapeData(b.drone_ids[0], -1)[0]
        assert drone[2] == pybullet.GEOM_SPHERE and drone[3][0] == pytest.approx(0.1)
        visual = pb.getVisualShapeData(b.drone_ids[0])[0]
        assert visual[2] == pybullet.GEOM_MESH and visual[7][:3] == pytest.approx((0.85, 0.15, 0.15))
        # a drone placed below the floor is removed from the world after one step
        pos, dirs = b.poses()
        pos[3] = [pos[3, 0], pos[3, 1], -1.0]
        b.set_state(pos, dirs, np.ones(6, bool), 0.0, 0.0, 0)
        kinds = b.step(jaxflock.BoidsPolicy.option(1))
        assert kinds[3] == 1 and b.drone_ids[3] is None and pb.getNumBodies() == 1 + 40 + 5


def test_headless_frames_and_gif(tmp_path):
    with BulletFlockEnv(Scene.reference(100, n_drones=5), "test") as b:
        frame = b.render(96, 64)
        assert frame.shape == (64, 96, 3) and frame.std() > 5  # not a blank image
        w = VideoWriter(str(tmp_path / "v.gif"), fps=10)
        for _ in range(3):
            b.step(jaxflock.BoidsPolicy.option(2))
            w.add(b.render(96, 64))
        w.close()
    from PIL import Image

    assert Image.open(tmp_path / "v.gif").n_frames == 3
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        VideoWriter(str(tmp_path / "v.avi"))


def test_replay_command_reports_agreement(tmp_path, capsys):
    import jax

    code = cli.main(
        [
            "replay",
            "--engine",
            "pybullet",
            "--obstacles",
            "250",
            "--drones",
            "8",
            "--steps",
            "60",
            "--resync",
            "0",
            "--quiet",
            "--out",
            str(tmp_path),
            "--video",
            str(tmp_path / "v.gif"),
            "--video-every",
            "30",
            "--video-size",
            "64x48",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    report = json.loads((tmp_path / "parity_report.json").read_text())
    for key in (
        "steps",
        "max_position_error",
        "events_jax",
        "events_pybullet",
        "events_agree",
        "alive_end_jax",
        "alive_end_pybullet",
    ):
        assert key in report
    assert report["steps"] == 60 and report["events_agree"] is True and report["max_position_error"] < 1e-9
    assert (tmp_path / "position_error.png").stat().st_size > 1000 and (tmp_path / "v.gif").exists()
    assert "engines agree" in out and "pybullet" in out
    assert not jax.config.jax_enable_x64  # the float64 replay left the process as it was


def test_replay_exits_non_zero_when_engines_disagree(tmp_path, capsys):
    # float32 JAX against float64 PyBullet cannot meet a 1e-12 tolerance
    for mode in (["--resync", "0"], []):  # a free run, and the default re-synchronised windows
        code = cli.main(
            [
                "replay",
                "--obstacles",
                "0",
                "--drones",
                "4",
                "--steps",
                "30",
                "--quiet",
                "--precision",
                "float32",
                "--tolerance",
                "1e-12",
                "--out",
                str(tmp_path),
                *mode,
            ]
        )
        assert code == 1
        assert "DISAGREE" in capsys.readouterr().out
        report = json.loads((tmp_path / "parity_report.json").read_text())
        assert report["agree"] is False and (report.get("mode") == "resync") == (not mode)


def test_replay_refuses_what_it_cannot_do(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cli.main(["replay", "--gui", "--out", str(tmp_path)]) == 2
    assert "needs a display" in capsys.readouterr().err
    assert cli.main(["replay", "--envs", "3", "--out", str(tmp_path)]) == 2
    assert cli.main(["record", "--out", str(tmp_path / "p.json")]) == 2
    assert "needs a display" in capsys.readouterr().err
