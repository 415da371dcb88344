"""Leader paths: file format, kinematics, the autopilot and the shipped paths."""

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

import jaxflock
from jaxflock.sim import autopilot, paths
from jaxflock.sim.paths import LeaderPath, PathError
from jaxflock.sim.scene import Scene


def test_round_trip(tmp_path):
    p = LeaderPath([0, 1, 2, 3, 4, 4], [1.0, 2.0, 3.0], yaw=0.5, name="mine")
    f = tmp_path / "mine.json"
    p.save(f)
    q = LeaderPath.load(str(f))
    np.testing.assert_array_equal(q.codes, p.codes)
    np.testing.assert_array_equal(q.start, p.start)
    assert q.yaw == 0.5 and q.name == "mine"
    assert json.loads(f.read_text())["codes"] == "012344"


def test_list_codes_and_default_angles(tmp_path):
    f = tmp_path / "p.json"
    f.write_text(json.dumps({"start": {"position": [0, 0, 5]}, "codes": [0, 4, 4]}))
    p = LeaderPath.load(str(f))
    assert len(p) == 3 and p.yaw == 0.0 and p.pitch == 0.0


@pytest.mark.parametrize(
    "codes,msg", [("0105", "'5' at step 3"), ("00x", "'x' at step 2"), ([0, 7], "7 at step 1"), ([0, 1.5], "1.5")]
)
def test_bad_codes_are_named(tmp_path, codes, msg):
    f = tmp_path / "bad.json"
    f.write_text(json.dumps({"start": {"position": [0, 0, 5]}, "codes": codes}))
    with pytest.raises(PathError, match=msg.replace("(", r"\(")):
        LeaderPath.load(str(f))


def test_missing_start_pose(tmp_path):
    f = tmp_path / "nostart.json"
    f.write_text(json.dumps({"codes": "000"}))
    with pytest.raises(PathError, match="no start pose"):
        LeaderPath.load(str(f))


def test_unknown_name_and_missing_file():
    with pytest.raises(PathError, match="unknown path 'nope'"):
        LeaderPath.load("nope")
    with pytest.raises(PathError, match="does not exist"):
        LeaderPath.load("/tmp/definitely/not/here.json")


def test_kinematics_by_hand():
    p = LeaderPath([4] * 10 + [2] * 20 + [1], [0, 0, 10])
    yaw, pitch = p.angles()
    assert yaw[10] == pytest.approx(0.1)
    assert yaw[30] == pytest.approx(2 * math.pi - 0.1)  # modulo 2 pi
    assert pitch[31] == pytest.approx(0.01)
    traj = p.trajectory()
    np.testing.assert_allclose(traj[1], [0.1 * math.cos(0.01), 0.1 * math.sin(0.01), 10])


def test_autopilot_on_a_random_field_is_clear_by_brute_force():
    import jax

    scene = Scene.random(jax.random.PRNGKey(11), 700)
    cfg = autopilot.AutopilotConfig(x_goal=250.0, clearance=1.5)
    p = autopilot.autopilot(scene, "climb", config=cfg)
    traj = p.trajectory()
    assert traj[-1, 0] >= 250.0 and traj[-2, 0] < 250.0
    gaps = np.linalg.norm(traj[:, None, :] - scene.centres[None], axis=-1) - scene.radii[None]
    assert gaps.min() >= 1.5
    assert set(np.unique(p.codes)) <= {0, 1, 2, 3, 4}


@pytest.fixture(scope="module")
def shipped():
    return {name: LeaderPath.load(name) for name in paths.SHIPPED}


def test_shipped_paths_fly_through_the_field_inside_its_extent(shipped):
    for name, p in shipped.items():
        traj = p.trajectory()
        assert traj[-1, 0] >= 630.0, name
        np.testing.assert_allclose(p.start, Scene.reference(0).starts[0])
        inside = traj[traj[:, 0] >= 30]
        assert np.abs(inside[:, 1]).max() < 40 - 5 and inside[:, 2].min() > 0 + 4 and inside[:, 2].max() < 40 - 4, name


def test_shipped_paths_clear_every_reference_centre_by_max_radius_plus_margin(shipped):
    centres = Scene.reference(1500).centres
    for name, p in shipped.items():
        d, _ = cKDTree(centres).query(p.trajectory())
        assert d.min() >= 3.0 + autopilot.SHIPPED_MARGIN, (name, d.min())


def test_shipped_paths_differ(shipped):
    trajs = {n: p.trajectory() for n, p in shipped.items()}
    names = list(trajs)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            # compare the (y, z) profiles at the same x
            xs = np.linspace(30, 630, 200)
            ya = np.stack([np.interp(xs, trajs[a][:, 0], trajs[a][:, k]) for k in (1, 2)], 1)
            yb = np.stack([np.interp(xs, trajs[b][:, 0], trajs[b][:, k]) for k in (1, 2)], 1)
            assert np.linalg.norm(ya - yb, axis=1).mean() > 5.0, (a, b)


def test_make_paths_reproduces_the_shipped_files(tmp_path, shipped):
    autopilot.make_shipped_paths(str(tmp_path))
    for name, p in shipped.items():
        q = LeaderPath.load(str(tmp_path / f"{name}.json"))
        np.testing.assert_array_equal(q.codes, p.codes)


@pytest.mark.parametrize("name", paths.SHIPPED)
def test_leader_survives_each_shipped_path_in_every_reference_field(name):
    # a 2-drone swarm whose member hits the floor at once: the leader then flies alone
    scenes = []
    for m in (0, 250, 500, 750, 1000, 1250, 1500):
        ref = Scene.reference(m, n_drones=2)
        starts = ref.starts.copy()
        starts[1] = [starts[0, 0], starts[0, 1], -5.0]  # below the floor: removed on step 0
        scenes.append(dataclasses.replace(ref, starts=starts))
    env = jaxflock.FlockEnv(scenes, name)
    run = env.rollout(jaxflock.BoidsPolicy.option(4), chunk=1000)
    p = LeaderPath.load(name)
    for m, e in zip((0, 250, 500, 750, 1000, 1250, 1500), run.per_env()):
        assert e["steps"] == len(p) and e["alive_end"] == 1, (name, m, e)
    # the JAX float32 leader stays on the float64 host trajectory
    np.testing.assert_allclose(np.asarray(run.final_state.pos[:, 0]), np.tile(p.trajectory()[-1], (7, 1)), atol=0.05)
