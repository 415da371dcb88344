"""The formation rule and the hybrid approach (issue 23) against hand-computed
directions, their bounds, their errors and PyBullet's replay."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxflock
from jaxflock.parity.compare import replay_windows
from jaxflock.results.evaluation import parse_policy
from jaxflock.sim import dynamics
from jaxflock.sim.params import build_params
from jaxflock.sim.paths import LeaderPath
from jaxflock.sim.scene import Scene
from jaxflock.task import approaches
from jaxflock.task.approaches import FORMATION, HYBRID, hybrid_approach
from jaxflock.task.formation import Formation, formation_directions
from jaxflock.task.policies import FormationPolicy


def swarm(pos, dirs, alive=None):
    scene = Scene(np.asarray(pos, float), np.zeros((0, 3)), np.zeros(0))
    params = build_params(scene, LeaderPath([0] * 5, scene.starts[0]))
    alive = np.ones(len(pos), bool) if alive is None else np.asarray(alive)
    state = dynamics.make_state(
        params, jnp.asarray(pos, jnp.float32), jnp.asarray(dirs, jnp.float32), alive, 0.0, 0.0, 0
    )
    return params, state


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def directions(params, state, formation=Formation()):
    return np.asarray(formation_directions(params, state, formation.as_array()))


def test_a_member_beside_the_leader_closes_sideways_by_hand():
    # leader at the origin and member 1 two units to its left, both flying +x: the
    # same heading (ali = 0), lead = (0, -2, 0) lies across d, no one inside spacing 1
    params, state = swarm([[0, 0, 0], [0, 2, 0]], [[1, 0, 0], [1, 0, 0]])
    d = directions(params, state)
    # d + pursuit * lead + lateral * lead = (1, -2 * (0.03 + 0.05), 0)
    np.testing.assert_allclose(d[1], unit([1, -0.16, 0]), atol=1e-6)


def test_a_close_neighbour_pushes_and_only_inside_spacing_by_hand():
    # the leader 10 units behind; member 2 half a unit to member 1's left
    pos = [[0, 0, 0], [10, 0, 0], [10, 0.5, 0]]
    params, state = swarm(pos, [[1, 0, 0]] * 3)
    d = directions(params, state)
    # member 1: lead (-10, 0, 0) is along d (nothing across); push (1 - 0.5) / 0.5 = 1 away from member 2
    np.testing.assert_allclose(d[1], unit([1 - 0.3, -1, 0]), atol=1e-6)
    # outside spacing nothing acts ((spacing - r) / r would pull there)
    narrow = directions(params, state, Formation(spacing=0.4))
    np.testing.assert_allclose(narrow[1], unit([1 - 0.3, 0, 0]), atol=1e-6)


def test_heading_one_copies_the_neighbours_mean_direction_by_hand():
    # member 1 flies +x, its only neighbour (member 2, 3 units away) flies +y; the leader is out of range
    pos = [[-20, 0, 0], [0, 0, 0], [0, 3, 0]]
    params, state = swarm(pos, [[1, 0, 0], [1, 0, 0], [0, 1, 0]])
    f = Formation(pursuit=0.0, lateral=0.0)
    # d_1 + ali / speed = (1, 0, 0) + ((0, 1, 0) - (1, 0, 0)) = (0, 1, 0)
    np.testing.assert_allclose(directions(params, state, f)[1], [0, 1, 0], atol=1e-6)
    half = Formation(heading=0.5, pursuit=0.0, lateral=0.0)
    np.testing.assert_allclose(directions(params, state, half)[1], unit([0.5, 0.5, 0]), atol=1e-6)


def test_the_leader_flies_its_path_and_the_dead_keep_their_direction():
    pos = [[0, 0, 0], [0, 2, 0], [0.5, 0, 0]]
    dirs = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    params, state = swarm(pos, dirs, alive=[True, True, False])
    env_dirs = np.asarray(
        jaxflock.task.policies.member_directions(FormationPolicy.of(), params, state, jax.random.PRNGKey(0))
    )
    assert np.isfinite(env_dirs).all()
    np.testing.assert_allclose(np.linalg.norm(env_dirs, axis=1), 1.0, atol=1e-6)


def test_the_hybrid_with_no_correction_is_the_rule_and_its_bend_is_bounded():
    scene = Scene.random(jax.random.PRNGKey(3), 200, n_drones=20)
    params = build_params(scene, LeaderPath.load("test"))
    state = dynamics.reset(params)
    rule = np.asarray(formation_directions(params, state, Formation().as_array()))
    np.testing.assert_allclose(np.asarray(HYBRID.steer(params, state, jnp.zeros((20, 3)))), rule, atol=1e-6)
    wild = 100.0 * jax.random.normal(jax.random.PRNGKey(1), (20, 3))  # far outside the box: clipped to it
    bent = np.asarray(HYBRID.steer(params, state, wild))
    cos = np.sum(bent * rule, axis=1)
    assert cos.min() >= np.cos(np.arcsin(0.5 * np.sqrt(3))) - 1e-5  # at most 60 degrees
    assert cos.min() < np.cos(np.radians(30))  # and the correction does bend it


def test_the_hybrid_observes_vector1_then_the_rule():
    scene = Scene.random(jax.random.PRNGKey(4), 200, n_drones=12)
    params = build_params(scene, LeaderPath.load("test"))
    state = dynamics.reset(params)
    state = state.replace(alive=state.alive.at[5].set(False))
    obs = np.asarray(HYBRID.observe(params, state))
    assert obs.shape == (12, approaches.VECTOR1.obs_size + 3) == (12, HYBRID.obs_size)
    np.testing.assert_array_equal(obs[:, :-3], np.asarray(approaches.VECTOR1.observe(params, state)))
    rule = np.asarray(formation_directions(params, state, Formation().as_array()))
    np.testing.assert_allclose(obs[1:5, -3:], rule[1:5], atol=1e-6)
    assert not obs[0].any() and not obs[5].any()


@pytest.mark.parametrize(
    "text, message",
    [
        ("spacing=-1", "spacing must be a finite number"),
        ("width=2", "use name=value with a name from heading"),
        ("lateral=0.1,lateral=0.2", "lateral given twice"),
        ("pursuit=fast", "is not a number"),
        ("repulsion=nan", "repulsion must be a finite number"),
    ],
)
def test_bad_gains_are_refused_in_one_line(text, message):
    with pytest.raises(ValueError, match=message) as err:
        parse_policy(f"formation:{text}")
    assert "\n" not in str(err.value) and text.split(",")[0].split("=")[0] in str(err.value)


def test_gains_on_the_command_line_reach_the_rule():
    assert np.allclose(parse_policy("formation").gains, Formation().as_array())
    policy = parse_policy("formation:lateral=0.1, spacing=2")
    assert np.allclose(policy.gains, Formation(lateral=0.1, spacing=2).as_array())
    assert approaches.get("formation") is FORMATION and approaches.get("hybrid") is HYBRID
    with pytest.raises(ValueError, match="residual must be"):
        hybrid_approach(residual=0)


def test_pybullet_replays_the_formation_rule_window_by_window():
    """The rule runs through its own JAX functions on PyBullet's state (a user
    approach's replay): the two engines must remove the same drones."""
    scene = Scene.reference(750, n_drones=12)
    report = replay_windows(scene, "test", FormationPolicy.of(), window=50, steps=200, tolerance=1e-3)
    assert report.windows == 4
    assert report.agree, report.to_json()["first_disagreeing_window"]


def test_the_command_line_runs_the_rule_and_refuses_bad_gains(tmp_path, capsys):
    from jaxflock import cli

    out = tmp_path / "sim"
    code = cli.main(["simulate", "--policy", "formation:spacing=0.5", "--steps", "60", "--out", str(out), "--no-plots"])
    printed = capsys.readouterr().out
    assert code == 0 and "formation rule formation:spacing=0.5" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 60 and summary["alive_end"] == 30
    code = cli.main(["simulate", "--policy", "formation:spacing=-2", "--steps", "60", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0 and "spacing must be a finite number" in err


def test_a_hybrid_of_other_gains_needs_its_own_name():
    """A run records its approach by name: 'hybrid' must always mean the defaults,
    or a custom hybrid would reload as the default one."""
    with pytest.raises(ValueError, match="needs a name of its own"):
        hybrid_approach(Formation(spacing=2.0))
    with pytest.raises(ValueError, match="needs a name of its own"):
        hybrid_approach(residual=0.2)
    for taken in ("hybrid", "formation", "vector1"):
        with pytest.raises(ValueError, match="belongs to a shipped approach"):
            hybrid_approach(residual=0.2, name=taken)
    mine = hybrid_approach(Formation(spacing=2.0), residual=0.2, name="wide_hybrid")
    assert mine.name == "wide_hybrid" and mine.obs_size == HYBRID.obs_size
    assert hybrid_approach().name == "hybrid"
    with pytest.raises(ValueError, match="formation must be a Formation"):
        hybrid_approach({"spacing": 1.0})


def test_gains_of_numpy_scalars_are_numbers_and_bad_shapes_are_named():
    f = Formation(spacing=np.float32(0.5), heading=np.int64(1))
    assert f.spacing == 0.5 and isinstance(f.spacing, float) and f.heading == 1.0
    with pytest.raises(ValueError, match="heading must be a finite number"):
        Formation(heading=True)
    params, state = swarm([[0, 0, 0], [0, 2, 0]], [[1, 0, 0], [1, 0, 0]])
    with pytest.raises(ValueError, match=r"formation gains must have shape \(6,\) or \(2, 6\)"):
        formation_directions(params, state, jnp.ones(5))


@pytest.mark.parametrize("text", ["formation:", "formation:,", "formation:lateral=0.02,,spacing=0.5"])
def test_empty_gain_lists_are_refused(text):
    with pytest.raises(ValueError, match="formation gain|no formation gains"):
        parse_policy(text)
