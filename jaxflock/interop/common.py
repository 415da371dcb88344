"""What the Gymnasium and PettingZoo adapters share: the episode rules, one
swarm's jitted reset and step (the trainer's own
:func:`~jaxflock.learning.training_env.step_env`), spaces, the checks of a
user's actions and seeds, and the frame a ``render()`` draws."""

from __future__ import annotations

import functools

import gymnasium
import jax
import numpy as np

from .. import checks
from ..learning import training_env
from ..sim.dynamics import EnvParams, SwarmState
from ..sim.params import build_params
from ..sim.paths import LeaderPath
from ..sim.rules import DEFAULT, Rules
from ..sim.scene import Scene, check_count
from ..task import approaches

RENDER_MODES = ["rgb_array"]


def episode_config(approach, reward, episode_length, random_starts) -> training_env.RLConfig:
    """The episode rules (an :class:`~jaxflock.learning.training_env.RLConfig`) of a
    Gymnasium or PettingZoo adapter: the path's end is a time limit (truncation)."""
    return training_env.RLConfig(
        approach=approaches.get(approach),
        random_starts=checks.boolean("random_starts", random_starts),
        episode_length=check_count("episode_length", episode_length),
        reward=reward,
        path_end="truncation",
    )


def reward_scaling_of(value) -> float:
    """An adapter's factor on every reward it returns: a number above 0 (as
    the trainer's own ``reward_scaling``; a negative one would turn the
    reward into a cost, a string is not a number)."""
    return checks.number("reward_scaling", value, above=0.0, maximum=1e6)


def single_params(scene: Scene | None, path, rules: Rules = DEFAULT) -> EnvParams:
    """Device parameters of one swarm (default scene: ``Scene.reference(750)``)
    under ``rules`` (:class:`~jaxflock.sim.rules.Rules`, SPEC 3's by default)."""
    scene = Scene.reference(750) if scene is None else scene
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a jaxflock Scene, got {type(scene).__name__}")
    return build_params(scene, LeaderPath.load(path), rules=rules)


def _start(cfg, params, key):
    state = training_env.start_state(params, key, cfg)
    return state, cfg.approach.observe(params, state)


@functools.lru_cache(maxsize=None)
def compiled(cfg: training_env.RLConfig, reward_scaling: float = 1.0):
    """Jitted ``reset(params, key) -> (state, obs)``, ``step(params, state,
    steps, action) -> StepOut`` (:func:`jaxflock.learning.training_env.step_env`)
    and ``observe(params, state)`` of one swarm; cached per configuration, so
    equal adapters share programs."""
    return tuple(
        jax.jit(f)
        for f in (
            functools.partial(_start, cfg),
            functools.partial(swarm_step, cfg, reward_scaling),
            cfg.approach.observe,
        )
    )


def swarm_step(cfg: training_env.RLConfig, reward_scaling: float, params: EnvParams, state: SwarmState, steps, action):
    """:func:`jaxflock.learning.training_env.step_env` with the configuration first
    (for ``partial``), its rewards times the adapter's ``reward_scaling``."""
    out = training_env.step_env(params, state, steps, action, cfg)
    return out._replace(reward=out.reward * reward_scaling)


def key_from(rng: np.random.Generator) -> jax.Array:
    """A JAX PRNG key drawn from a numpy generator (so gymnasium's seeding drives it)."""
    return jax.random.PRNGKey(int(rng.integers(0, 2**62)))


def observation_box(size: int) -> gymnasium.spaces.Box:
    return gymnasium.spaces.Box(-np.inf, np.inf, (size,), np.float32)


def action_box(spec: approaches.Approach) -> gymnasium.spaces.Box:
    return gymnasium.spaces.Box(spec.action_low, spec.action_high, (spec.action_size,), np.float32)


def check_action(what: str, value, space: gymnasium.spaces.Box, row_name=None) -> np.ndarray:
    """``value`` as a float32 array of ``space``'s shape, or a one-line
    ValueError naming ``what`` (wrong shape, not numbers, NaN/inf, outside
    the box). ``row_name(k)`` names row ``k`` of a batch in messages."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be an array of numbers, got {str(value)[:80]!r}") from None
    if a.shape != space.shape:
        raise ValueError(f"{what} must have shape {space.shape}, got {a.shape}")

    def where(index) -> str:
        return f"{what}[{', '.join(map(str, index))}]" + (f" ({row_name(int(index[0]))})" if row_name else "")

    bad = np.argwhere(~np.isfinite(a))
    if bad.size:
        raise ValueError(f"{where(bad[0])} is {float(a[tuple(bad[0])])!r}: actions must be finite")
    a32 = a.astype(np.float32)
    # compared in float32, as the box is: a float32 sample at the low bound must pass
    bad = np.argwhere((a32 < space.low) | (a32 > space.high))
    if bad.size:
        lo, hi = float(space.low.flat[0]), float(space.high.flat[0])
        raise ValueError(f"{where(bad[0])} = {float(a[tuple(bad[0])])!r} lies outside the action box [{lo:g}, {hi:g}]")
    return a32


def check_seed(seed) -> int | None:
    """``seed`` as an int >= 0 (or None), else a one-line ValueError."""
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ValueError(f"seed must be an integer >= 0 or None, got {seed!r}")
    return None if seed is None else int(seed)


def check_render_mode(mode):
    if mode is not None and mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {mode!r}")
    return mode


def render_frame(params: EnvParams, state: SwarmState, size: int = 480, window: float = 15.0) -> np.ndarray:
    """An RGB frame, uint8 [size, size, 3]: a 3-D scatter of the alive drones
    (leader red, members blue) and the obstacle centres within ``window``
    units of the leader (grey, marker area growing with the radius)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    pos, alive = np.asarray(state.pos, np.float64), np.asarray(state.alive)
    lead = pos[0]
    m = int(params.n_obstacles)
    centres, radii = np.asarray(params.centres, np.float64)[:m], np.asarray(params.radii, np.float64)[:m]
    near = np.all(np.abs(centres - lead) < window, axis=1)
    members = alive & (np.arange(pos.shape[0]) > 0)
    fig = Figure(figsize=(size / 100, size / 100), dpi=100)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    ax.scatter(*centres[near].T, s=20 * radii[near] ** 2, c="grey", alpha=0.35)
    ax.scatter(*pos[members].T, s=6, c="tab:blue")
    ax.scatter(*lead[:, None], s=30, c="tab:red")
    for axis, set_lim in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
        set_lim(lead[axis] - window, lead[axis] + window)
    ax.set_title(f"step {int(state.t)}, members alive {int(members.sum())}/{pos.shape[0] - 1}", fontsize=9)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
