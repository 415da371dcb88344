"""The rule sets (SPEC 7 beside SPEC 3): the box geometry against PyBullet's
own broadphase, the removal rules on hand-built cases, both engines at a
box's edge, and float64 windows of whole steps under the paper's rules."""

import dataclasses
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pybullet
import pytest

import jaxflock
from jaxflock.parity import BulletFlockEnv
from jaxflock.parity.bullet_paper import CONE_MESH, CONE_VERTICES, paper_quaternion
from jaxflock.parity.compare import replay_windows
from jaxflock.sim import contacts, dynamics
from jaxflock.sim.rules import CONTACT_THRESHOLD, FLOOR_BOXES, PAPER, QUERY_HALF, Rules
from jaxflock.sim.scene import Scene

FAR = np.array([40.0, 45.0, 20.0])  # outside the field's y range: no obstacle near


# ----------------------------------------------------------------- the value
def test_rules_parse_name_and_refuse_bad_values():
    assert Rules.parse("default") == Rules() and Rules().name == "default"
    assert Rules.parse("paper") == PAPER and PAPER.name == "paper"
    r = Rules.parse("contacts=boxes, update=sequential")
    assert (r.contacts, r.removal, r.update, r.leader) == ("boxes", "both", "sequential", "protected")
    assert Rules.parse(r.name) == r
    with pytest.raises(ValueError, match="rules contacts must be one of spheres, boxes, boxes-stepped, got 'cubes'"):
        Rules.parse("contacts=cubes")
    with pytest.raises(ValueError, match="cannot read rules 'papers'"):
        Rules.parse("papers")
    with pytest.raises(ValueError, match="cannot read rules ''"):
        Rules.parse("")
    with pytest.raises(ValueError, match="give contacts twice"):
        Rules.parse("contacts=boxes,contacts=spheres")
    long = "contacts=" + "x" * 10_000
    with pytest.raises(ValueError) as err:
        Rules.parse(long)
    assert len(str(err.value)) < 300  # the value is shortened, not quoted whole


def test_a_rule_sets_name_is_taken_where_a_value_is():
    scene = Scene.reference(0, n_drones=4)
    assert jaxflock.FlockEnv(scene, "test", rules="paper").params.rules == PAPER
    from jaxflock.results.evaluation import paper_note

    assert "its own rules (one-sided box contacts" in paper_note(Rules())
    assert "own, unpublished path" in paper_note(PAPER)
    assert "switches only contacts=boxes" in paper_note(Rules("boxes"))


def test_jaxmarl_refuses_rules_that_contradict_its_parameters():
    pytest.importorskip("jaxmarl")
    from jaxflock.interop import FlockMultiAgentEnv
    from jaxflock.sim.params import build_params

    params = build_params(Scene.reference(0, n_drones=4), jaxflock.load_path("test"))
    with pytest.raises(ValueError, match="rules 'paper' given with parameters built under 'default'"):
        FlockMultiAgentEnv(params, rules="paper")
    assert FlockMultiAgentEnv(Scene.reference(0, n_drones=4), rules="paper").params.rules == PAPER


def test_combinations_that_cannot_run_are_refused():
    scene = Scene.reference(0, n_drones=5)
    with pytest.raises(ValueError, match="synchronous step with avoidance of drones or obstacles"):
        jaxflock.FlockEnv(scene, "test", rules=Rules(contacts="boxes"), step_kernel=True)
    jaxflock.FlockEnv(scene, "test", rules=PAPER, step_kernel=True)  # the sequential kernel's
    with pytest.raises(ValueError, match="not rules 'avoidance=bodies'"):
        jaxflock.FlockEnv(scene, "test", rules=Rules(avoidance="bodies"), step_kernel=True)
    for avoidance in ("drones", "obstacles"):  # the two the kernel computes
        jaxflock.FlockEnv(scene, "test", rules=Rules(avoidance=avoidance), step_kernel=True)
    with pytest.raises(ValueError, match="sequential update needs all-pairs neighbours"):
        jaxflock.FlockEnv(scene, "test", rules=PAPER, neighbour_list=True)
    with pytest.raises(ValueError, match="rules must be a jaxflock.Rules"):
        jaxflock.FlockEnv(scene, "test", rules=3)
    with pytest.raises(ValueError, match="default rules"):
        BulletFlockEnv(scene, "test", visuals=False, rules=Rules("boxes"))
    with pytest.raises(ValueError, match="default rules .avoidance of drones or obstacles"):
        BulletFlockEnv(scene, "test", visuals=False, rules=Rules(avoidance="bodies"))  # one plane, not two floor bodies


# ---------------------------------------------- the box against PyBullet itself
def _paper_rotation(direction):
    return np.array(pybullet.getMatrixFromQuaternion(paper_quaternion(direction))).reshape(3, 3)


def test_drone_boxes_are_pybullets_broadphase_boxes():
    """Points just inside and just outside each face of the JAX box, asked of
    PyBullet's getOverlappingObjects around a moved cone body: the two agree
    on all of them (the SPEC's 'box of the rotated vertices' does not)."""
    client = pybullet.connect(pybullet.DIRECT)
    try:
        # the mesh file the paper-rules environment loads, as PyBullet reads it
        shape = pybullet.createCollisionShape(pybullet.GEOM_MESH, fileName=CONE_MESH, physicsClientId=client)
        body = pybullet.createMultiBody(0, shape, basePosition=[0, 0, 5], physicsClientId=client)
        rng = np.random.default_rng(3)
        with jax.enable_x64(True):
            for _ in range(12):
                p = rng.uniform(-5, 5, 3) + [0, 0, 10]
                d = rng.normal(size=3)
                d /= np.linalg.norm(d)
                pybullet.resetBasePositionAndOrientation(body, p.tolist(), paper_quaternion(d), physicsClientId=client)
                a, b = contacts.body_angles(jnp.asarray(np.stack([d, d])), 0.0, 0.0)  # row 1: a member
                centre, half = (np.asarray(x)[1] for x in contacts.drone_boxes(jnp.asarray(np.stack([p, p])), a, b))
                # the body's axis is (cos b, sin b, 0), not the direction (SPEC 7)
                assert np.allclose(_paper_rotation(d)[:, 0], [math.cos(b[1]), math.sin(b[1]), 0.0])
                for axis in range(3):
                    for sign in (-1, 1):
                        for inside, gap in ((True, -1e-7), (False, 1e-7)):
                            q = centre.copy()
                            q[axis] += sign * (half[axis] + QUERY_HALF + gap)
                            hits = pybullet.getOverlappingObjects(
                                (q - QUERY_HALF).tolist(), (q + QUERY_HALF).tolist(), physicsClientId=client
                            )
                            found = any(h[0] == body for h in hits or ())
                            jax_says = bool(
                                contacts.point_in_boxes(jnp.asarray(q[None]), centre[None], half[None])[0, 0]
                            )
                            assert found == inside == jax_says, (axis, sign, inside)
                # the vertex box plus 0.002 (SPEC 7's wording) is smaller than what PyBullet tests
                w = p + np.asarray(CONE_VERTICES) @ _paper_rotation(d).T
                assert np.all(centre + half > w.max(axis=0) + 0.002 + 0.019)
    finally:
        pybullet.disconnect(client)


# --------------------------------------------- removal rules, hand-built cases
def _pair_state(env, offset, lead_dir=(1.0, 0, 0), member_dir=(1.0, 0, 0), n=4):
    """Leader at FAR, member 1 at FAR + (0, 0, 10), member 2 at member 1 + offset, the rest far apart."""
    pos = np.array([FAR + [0, 0, 10.0 * (k > 0)] + [0, 0, 3.0 * k * (k > 2)] for k in range(n)])
    pos[2] = pos[1] + np.asarray(offset)
    dirs = np.tile(np.asarray(member_dir, float), (n, 1))
    dirs[0] = lead_dir
    return dynamics.make_state(env.params, pos, dirs, np.ones(n, bool), 0.0, 0.0, 0), pos, dirs


@pytest.mark.parametrize(
    "rules, removed",
    [
        (Rules(), {1, 2}),  # spheres 0.15 apart: both
        (Rules(removal="one-sided"), {1}),  # the lower index, tested first
        (Rules("boxes"), {1, 2}),  # 2's centre in 1's box: both
        (Rules("boxes", "one-sided"), {2}),  # only the drone whose centre is in the other's box
    ],
)
def test_synchronous_removal_of_a_touching_pair(rules, removed):
    # member 2 sits 0.15 ahead of member 1 on 1's axis: inside 1's cone box, 1 not in 2's
    env = jaxflock.FlockEnv(Scene.reference(0, n_drones=4), "test", rules=rules)
    state, _, dirs = _pair_state(env, (0.15, 0, 0))
    # nobody moves relative to the others (all fly +x): contacts at the new positions
    _, kinds = env.step_directions(state, jnp.asarray(dirs, state.dir.dtype))
    assert set(np.flatnonzero(np.asarray(kinds))) == removed
    assert all(int(kinds[i]) == dynamics.DRONE for i in removed)


@pytest.mark.parametrize("leader, removed", [("protected", {1}), ("exposed", {0})])
def test_the_leader_under_one_sided_box_contacts(leader, removed):
    # the leader's centre 0.2 ahead of member 1's base, inside 1's box: exposed, the leader goes
    env = jaxflock.FlockEnv(Scene.reference(0, n_drones=4), "test", rules=Rules("boxes", "one-sided", leader=leader))
    pos = np.array([FAR, FAR - [0.2, 0, 0], FAR + [0, 20, 0], FAR + [0, 40, 0]])
    dirs = np.tile([1.0, 0, 0], (4, 1))
    state = dynamics.make_state(env.params, pos, dirs, np.ones(4, bool), 0.0, 0.0, 0)
    # all fly about +x: the leader stays 0.2 ahead of member 1's base, inside 1's box
    new, kinds = env.step_directions(state, jnp.asarray(dirs, state.dir.dtype))
    got = set(np.flatnonzero(np.asarray(kinds)))
    if leader == "exposed":
        assert got == {0} and bool(new.done)  # SPEC 7: the leader's removal ends the episode
    else:
        assert got == set() and not bool(new.done)  # protected, and the member's centre is in no box


# ------------------------------------------------ both engines, at a box's edge
def _one_step_both(scene, pos, dirs, rules=PAPER):
    with jax.enable_x64(True):
        env = jaxflock.FlockEnv(scene, "test", rules=rules)
        state = dynamics.make_state(env.params, pos, dirs, np.ones(len(pos), bool), 0.0, 0.0, 0)
        _, kinds = env.step_directions(state, jnp.asarray(dirs))
    with BulletFlockEnv(scene, "test", visuals=False, rules=rules) as bullet:
        bullet.set_state(pos, dirs, np.ones(len(pos), bool), 0.0, 0.0, 0)
        b_kinds = bullet.step_directions(dirs)
    return np.asarray(kinds), b_kinds


@pytest.mark.parametrize("inside", [True, False])
def test_a_member_just_inside_and_just_outside_anothers_box_in_both_engines(inside):
    scene = Scene.reference(0, n_drones=4)
    d = np.array([0.6, 0.3, 0.5])
    d /= np.linalg.norm(d)
    pos = np.array([FAR, FAR + [0, 0, 10], FAR + [0, 30, 0], FAR + [0, 60, 0]])
    with jax.enable_x64(True):
        a, b = contacts.body_angles(jnp.asarray(np.stack([d, d])), 0.0, 0.0)
        centre, half = (np.asarray(x)[1] for x in contacts.drone_boxes(jnp.asarray(pos[:2]), a, b))
    # member 2 is tested after member 1 has moved (sequential): place it at 1's new box
    moved_centre = centre + scene.world.speed * d
    pos[2] = moved_centre + [0, 0, half[2] + QUERY_HALF + (-1e-7 if inside else 1e-7)]
    dirs = np.tile(d, (4, 1))
    dirs[0] = [1.0, 0, 0]
    kinds, b_kinds = _one_step_both(scene, pos, dirs)
    np.testing.assert_array_equal(kinds, b_kinds)
    assert (kinds[2] == dynamics.DRONE) == inside and kinds[1] == dynamics.NONE


STEPPED = dataclasses.replace(PAPER, contacts="boxes-stepped")


@pytest.mark.parametrize("rules, grown", [(PAPER, 0.0), (STEPPED, CONTACT_THRESHOLD)], ids=["boxes", "boxes-stepped"])
@pytest.mark.parametrize("dz, kind", [(-1e-7, dynamics.FLOOR), (1e-7, dynamics.NONE)])
def test_the_floor_box_edge_in_both_engines(dz, kind, rules, grown):
    # PyBullet's query on its own floor box: top 0.1 as built, 0.12 once its world is stepped
    scene = Scene.reference(0, n_drones=3)
    top = FLOOR_BOXES[1][1][2] + grown
    pos = np.array([FAR, [200.0, 0.0, top + QUERY_HALF + dz], FAR + [0, 30, 0]])
    dirs = np.tile([1.0, 0, 0], (3, 1))
    kinds, b_kinds = _one_step_both(scene, pos, dirs, rules)
    np.testing.assert_array_equal(kinds, b_kinds)
    assert kinds[1] == kind


@pytest.mark.parametrize("rules, grown", [(PAPER, 0.0), (STEPPED, CONTACT_THRESHOLD)], ids=["boxes", "boxes-stepped"])
@pytest.mark.parametrize("inside", [True, False])
def test_an_obstacle_cube_edge_in_both_engines(inside, rules, grown):
    # a member just inside or outside obstacle 0's cube, centre +- (r + grown), on one axis
    scene = Scene.reference(750, n_drones=3)
    c, r = np.asarray(scene.centres[0], float), float(scene.radii[0])
    member = c + [0.0, 0.0, r + grown + QUERY_HALF + (-1e-7 if inside else 1e-7)]
    pos = np.array([FAR, member, FAR + [0, 30, 0]])
    dirs = np.tile([1.0, 0, 0], (3, 1))
    kinds, b_kinds = _one_step_both(scene, pos, dirs, rules)
    np.testing.assert_array_equal(kinds, b_kinds)
    assert (kinds[1] == dynamics.OBSTACLE) == inside


def test_below_the_floor_height_is_kind_floor_first_in_both_engines():
    # member 2 sits below z = 0.0001 inside member 1's box, past the floor bodies (x > 1500):
    # the paper's code tests the height first, so it is kind floor, not drone, in both engines
    scene = Scene.reference(0, n_drones=4)
    pos = np.array([FAR, [1600.0, 0.0, 0.05], [1600.2, 0.0, 0.00005], FAR + [0, 30, 0]])
    dirs = np.tile([1.0, 0, 0], (4, 1))
    kinds, b_kinds = _one_step_both(scene, pos, dirs)
    np.testing.assert_array_equal(kinds, b_kinds)
    assert kinds[2] == dynamics.FLOOR and kinds[1] == dynamics.NONE


@pytest.mark.parametrize("update", ["synchronous", "sequential"])
def test_a_protected_leader_spares_itself_under_one_sided_spheres(update):
    # member 1 0.15 behind the leader: the leader would go first (one-sided, lower index /
    # first turn); protected, the member it touches is removed instead, in both updates
    env = jaxflock.FlockEnv(Scene.reference(0, n_drones=4), "test", rules=Rules(removal="one-sided", update=update))
    pos = np.array([FAR, FAR - [0.15, 0, 0], FAR + [0, 20, 0], FAR + [0, 40, 0]])
    dirs = np.tile([1.0, 0, 0], (4, 1))
    state = dynamics.make_state(env.params, pos, dirs, np.ones(4, bool), 0.0, 0.0, 0)
    new, kinds = env.step_directions(state, jnp.asarray(dirs, state.dir.dtype))
    assert set(np.flatnonzero(np.asarray(kinds))) == {1} and int(kinds[1]) == dynamics.DRONE
    assert bool(new.alive[0]) and not bool(new.done)


# ------------------------------------------------------- windows, whole steps
def test_paper_rules_float64_windows_agree_with_pybullet():
    """SPEC 6.2 under SPEC 7: 400 steps of option 2 in windows of 100, every
    window event for event and to 1e-6 (whole episodes: docs/rules.md)."""
    scene = Scene.reference(750)
    with jax.enable_x64(True):
        report = replay_windows(scene, "test", jaxflock.BoidsPolicy.option(2), window=100, steps=400, rules=PAPER)
    assert report.windows == 4 and report.agree, report.to_json()["first_disagreeing_window"]
    assert report.max_window_position_error < 1e-6


def test_windows_catch_a_rule_mismatch():
    # the JAX side on the default rules, PyBullet on the paper's: the windows must disagree
    scene = Scene.reference(750)
    with jax.enable_x64(True), BulletFlockEnv(scene, "test", visuals=False, rules=PAPER) as paper_bullet:
        with pytest.raises(ValueError, match="follows rules 'paper', not 'default'"):  # named: refused at once
            replay_windows(scene, "test", jaxflock.BoidsPolicy.option(4), window=100, steps=10, bullet=paper_bullet)
        paper_bullet.rules = Rules()  # a label that lies: only the dynamics can tell
        report = replay_windows(
            scene, "test", jaxflock.BoidsPolicy.option(4), window=100, steps=400, bullet=paper_bullet
        )
    assert not report.agree


def test_default_rules_are_the_default_step_bit_for_bit():
    scene = Scene.reference(750)
    a = jaxflock.FlockEnv(scene, "test").rollout(jaxflock.BoidsPolicy.option(4), steps=300)
    b = jaxflock.FlockEnv(scene, "test", rules=Rules()).rollout(jaxflock.BoidsPolicy.option(4), steps=300)
    np.testing.assert_array_equal(np.asarray(a.final_state.pos), np.asarray(b.final_state.pos))


# -------------------------------------------------------------- the commands
def _cli(capsys, *argv):
    from jaxflock import cli

    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_simulate_under_paper_rules_records_them_and_says_so(tmp_path, capsys):
    small = ["--obstacles", "250", "--drones", "8", "--steps", "200", "--quiet", "--no-plots"]
    code, out, err = _cli(capsys, "simulate", *small, "--rules", "paper", "--out", tmp_path / "p")
    assert code == 0, err
    summary = json.loads((tmp_path / "p" / "summary.json").read_text())
    assert summary["rules"] == {**PAPER.as_dict()}
    assert (
        "rules: paper (boxes contacts, removal one-sided, sequential update, leader exposed, "
        "avoiding obstacles, drones and floor bodies)"
    ) in out
    code, out, err = _cli(
        capsys, "simulate", *small, "--rules", "paper", "--update", "synchronous", "--out", tmp_path / "s"
    )
    assert code == 0, err
    assert json.loads((tmp_path / "s" / "summary.json").read_text())["rules"]["name"] == (
        "contacts=boxes,removal=one-sided,leader=exposed,avoidance=bodies"
    )
    code, out, err = _cli(capsys, "simulate", "--rules", "contacts=cubes", "--out", tmp_path / "x")
    assert code == 2 and len(err.strip().splitlines()) == 1 and "contacts" in err and "cubes" in err


def test_the_default_table_says_where_the_paper_gap_comes_from(tmp_path, capsys):
    code, out, err = _cli(capsys, "simulate", "--steps", "50", "--quiet", "--no-plots", "--out", tmp_path / "d")
    assert code == 0, err
    assert "paper (Table 2)" in out and "its own rules (one-sided box contacts" in out and "--rules paper" in out


@pytest.mark.slow  # minutes: the full suite's, not the fast lane's
def test_train_under_paper_rules_records_them(tmp_path, capsys):
    recipe = tmp_path / "tiny.toml"
    recipe.write_text(
        'name = "tiny"\n[train]\napproach = "vector1"\nnum_timesteps = 100\nnum_envs = 2\nbatch_size = 2\n'
        "num_minibatches = 2\nunroll_length = 5\nepisode_length = 50\nn_drones = 6\n"
        'policy_hidden_layer_sizes = [8, 8]\nvalue_hidden_layer_sizes = [8, 8]\nrules = "paper"\n'
    )
    code, _, err = _cli(capsys, "train", "--config", recipe, "--out", tmp_path / "run", "--quiet")
    assert code == 0, err
    assert json.loads((tmp_path / "run" / "config.json").read_text())["rules"] == PAPER.record  # every field
    code, _, err = _cli(
        capsys, "train", "--config", recipe, "--update", "synchronous", "--out", tmp_path / "r2", "--quiet"
    )
    assert code == 0, err
    saved = json.loads((tmp_path / "r2" / "config.json").read_text())
    assert saved["rules"] == PAPER.with_update("synchronous").record
    from jaxflock.learning.ppo import PPOConfig

    # always recorded in full, so a record keeps its meaning when a default changes (as on 2026-12-20)
    assert PPOConfig(approach="vector1").to_json()["rules"] == Rules().record


@pytest.mark.slow  # minutes: the full suite's, not the fast lane's
def test_training_under_paper_rules_is_deterministic(tmp_path):
    from jaxflock.learning import checkpoint
    from jaxflock.learning.ppo import PPOConfig
    from jaxflock.learning.run import train

    cfg = PPOConfig(
        approach="vector1",
        num_timesteps=200,
        num_envs=2,
        batch_size=2,
        num_minibatches=2,
        unroll_length=5,
        episode_length=50,
        n_drones=6,
        policy_hidden_layer_sizes=(8, 8),
        value_hidden_layer_sizes=(8, 8),
        rules="paper",
    )
    assert cfg.rules == PAPER and PPOConfig.from_json(cfg.to_json()).rules == PAPER
    params = []
    for name in ("a", "b"):
        train(cfg, str(tmp_path / name), quiet=True)
        params.append(jax.tree_util.tree_leaves(checkpoint.load_policy(str(tmp_path / name))))
    for x, y in zip(*params):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    default = dataclasses.replace(cfg, rules="default")
    train(default, str(tmp_path / "d"), quiet=True)
    other = jax.tree_util.tree_leaves(checkpoint.load_policy(str(tmp_path / "d")))
    assert any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(params[0], other))


def test_a_model_run_under_other_rules_than_its_training_says_so(tmp_path, capsys):
    model = os.path.join(os.path.dirname(__file__), "..", "experiments", "paper_rules", "models", "vector1_small_paper")
    args = ["--scenes", "1", "--steps", "20", "--no-plots", "--quiet"]
    code, out, err = _cli(capsys, "evaluate", model, *args, "--out", tmp_path / "a")
    assert code == 0, err
    # trained (before SPEC 3.3's amendment) under the paper's rules with obstacles-only avoidance
    legacy_paper = "contacts=boxes,removal=one-sided,update=sequential,leader=exposed,avoidance=obstacles"
    assert f"was trained under rules {legacy_paper}; this ran under rules default" in out
    code, out, err = _cli(capsys, "evaluate", model, *args, "--rules", "paper", "--out", tmp_path / "b")
    assert code == 0, err
    assert f"was trained under rules {legacy_paper}; this ran under rules paper" in out
    assert json.loads((tmp_path / "b" / "evaluation.json").read_text())["rules"]["name"] == "paper"
    code, out, err = _cli(capsys, "evaluate", model, *args, "--rules", legacy_paper, "--out", tmp_path / "c")
    assert code == 0, err
    assert "was trained under" not in out


def test_stepped_boxes_are_recorded_and_an_old_paper_record_reads_as_built():
    # a record keeps its meaning: "paper" written before the avoidance field had the boxes as built
    assert Rules.from_record("paper").contacts == "boxes"
    assert Rules.from_record(STEPPED.record) == STEPPED and STEPPED.record.startswith("contacts=boxes-stepped,")
    assert STEPPED.static_growth == CONTACT_THRESHOLD and PAPER.static_growth == 0.0
    # the grid reaches the grown cube's corner
    assert STEPPED.grid_reach(2.0, 0.1) == (2.0 + CONTACT_THRESHOLD) * math.sqrt(3.0) + QUERY_HALF
    assert PAPER.grid_reach(2.0, 0.1) == 2.0 * math.sqrt(3.0) + QUERY_HALF
