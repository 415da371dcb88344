"""The learning environment of SPEC 5: observations, rewards and episode ends
for one swarm, with resets that start part-way along the path.

Functional, like :mod:`jaxflock.sim.dynamics`: ``reset(params, key, cfg)`` and
``step(params, state, action, cfg)`` for one swarm; the trainer vmaps them
over environments. ``step`` replaces an ended episode by a prepared start
state (auto-reset), so the batch never stops. Preparing a start costs about
as much as a step, so it is not done every step: the state carries one
prepared start, and ``refresh_start`` draws a new one (the trainer calls it
once per iteration, so episodes restart from fresh random starts).

Per-drone signals (shape [N]; the leader's row is never valid):

- ``valid``: the member was alive before the step, so the transition is real.
- ``reward``: the run's reward function (:mod:`jaxflock.learning.rewards`;
  SPEC 5's by default: -500 hit an obstacle or the floor, -1000 hit a drone,
  else ``20 - |p_L - p_i|``); 0 where not valid. Unscaled: the trainer's
  ``reward_scaling`` (brax's hyperparameter) and an adapter's are applied by them.
- ``member_done``: the member's own trajectory ended (it was removed, or the
  episode terminated).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from .. import checks
from ..sim import dynamics, neighbours, update
from ..sim.dynamics import EnvParams, SwarmState
from ..task import approaches, function_checks
from . import rewards

#: How an episode that uses up the path ends (:attr:`RLConfig.path_end`).
PATH_ENDS = ("termination", "truncation")


@dataclasses.dataclass(frozen=True)
class RLConfig:
    """Episode rules of the learning environment: the task a trainer learns
    (:class:`~jaxflock.learning.config.PPOConfig` nests one as ``task``) and an
    adapter steps. The one place these fields and their defaults live.

    Attributes:
      approach: the :class:`~jaxflock.task.approaches.Approach` learned (a value, or
        a registered name); not boids.
      random_starts: start each episode at a random step of the path, with
        the members at random offsets around the leader (SPEC 6's "random
        start points along the path"); else at the path start in the
        scene's layout.
      min_remaining: a random start leaves at least this many path steps.
      episode_length: truncate episodes after this many steps (0: no limit).
      start_box: member offsets from the leader for random starts, per axis
        (units; each > 0).
      reward: ``(before, after, kinds, params) -> [N]`` (SPEC 5's by default).
      truncation: ``(params, state) -> bool`` (SPEC 5's by default); the
        approach's own rule and the time limit are added to it.
      path_end: how an episode that uses up the leader's path ends:
        ``"termination"`` (SPEC 5: the episode ended, nothing is bootstrapped)
        or ``"truncation"`` (a time limit: the swarm could fly on, so its
        value is bootstrapped; the interop adapters' way, as Stable-Baselines3
        trains on them). No observation says how much path is left, so under
        ``"termination"`` the values near the end are not a function of what a
        member sees (docs/peer_trainer.md).
    """

    approach: approaches.Approach | str = "vector2"
    random_starts: bool = True
    min_remaining: int = 500
    episode_length: int = 1000
    start_box: tuple[float, float, float] = (10.0, 10.0, 2.5)
    reward: Callable = rewards.spec5_reward
    truncation: Callable = rewards.spec5_truncation
    path_end: str = "termination"

    def __post_init__(self):
        spec = approaches.get(self.approach)
        object.__setattr__(self, "approach", spec)
        object.__setattr__(self, "reward", rewards.resolve(self.reward, "reward"))
        object.__setattr__(self, "truncation", rewards.resolve(self.truncation, "truncation"))
        checks.choice("path_end", self.path_end, PATH_ENDS)
        checks.boolean("random_starts", self.random_starts)
        object.__setattr__(self, "episode_length", checks.integer("episode_length", self.episode_length, 0))
        object.__setattr__(self, "min_remaining", checks.integer("min_remaining", self.min_remaining, 1))
        box = tuple(self.start_box) if isinstance(self.start_box, (tuple, list)) else self.start_box
        if not (isinstance(box, tuple) and len(box) == 3):
            raise ValueError(f"start_box must be three lengths (x, y, z), got {self.start_box!r}")
        object.__setattr__(self, "start_box", tuple(checks.number("start_box", v, above=0.0) for v in box))
        if spec == approaches.BOIDS:
            raise ValueError("boids has fixed weights and nothing to learn: pick another approach")
        if spec.obs_size == 0:
            # a rule (formation): a learner would see nothing, and its box is the rule's gains
            raise ValueError(f"approach {spec.name!r} observes nothing (an empty observation): nothing to learn")


@struct.dataclass
class RLState:
    """One swarm's learning state.

    Attributes:
      swarm: the dynamics state.
      obs: [N, obs] (or [1, obs] for the centralised approach).
      steps: steps since the episode started.
      key: PRNG key for the next reset.
      reward, valid, member_done: [N] signals of the last step (see module doc).
      done: the episode ended at the last step (then ``swarm`` is a new episode).
      truncated: it ended by truncation (not termination).
      start, start_obs: the prepared start state of the next episode.
      overflow: a neighbour list overflowed at some step so far (sticky across
        episodes, so a check once in a while misses none; large swarms only).
    """

    swarm: SwarmState
    obs: jax.Array
    steps: jax.Array
    key: jax.Array
    reward: jax.Array
    valid: jax.Array
    member_done: jax.Array
    done: jax.Array
    truncated: jax.Array
    start: SwarmState
    start_obs: jax.Array
    overflow: jax.Array


def check_starts(cfg: RLConfig, params: EnvParams) -> None:
    """Random starts need a path longer than ``min_remaining`` (host-side,
    where the environments are built): else every start would silently be
    the path's first step."""
    import numpy as np

    if not cfg.random_starts:
        return
    shortest = int(np.min(np.asarray(params.path_len)))
    if shortest <= cfg.min_remaining:
        raise ValueError(
            f"min_remaining ({cfg.min_remaining:,}) must be below the shortest path's length ({shortest:,} steps): "
            "with random starts every episode would start at the path's first step"
        )


def start_state(params: EnvParams, key: jax.Array, cfg: RLConfig) -> SwarmState:
    """The swarm at the start of an episode (random start along the path if configured)."""
    if not cfg.random_starts:
        return dynamics.reset(params)
    k_step, k_off = jax.random.split(key)
    last = jnp.maximum(params.path_len - cfg.min_remaining, 0)
    start_step = jax.random.randint(k_step, (), 0, last + 1)
    n = params.starts.shape[0]
    half = jnp.asarray(cfg.start_box, params.starts.dtype)
    offsets = jax.random.uniform(k_off, (n, 3), params.starts.dtype, -half, half)
    return dynamics.reset(params, start_step, offsets)


def reset(params: EnvParams, key: jax.Array, cfg: RLConfig) -> RLState:
    key, k_now, k_next = jax.random.split(key, 3)
    spec = cfg.approach
    swarm = start_state(params, k_now, cfg)
    start = start_state(params, k_next, cfg)
    function_checks.check_approach(spec, params, swarm)
    function_checks.check_reward(cfg.reward, cfg.truncation, params, swarm)
    n = swarm.pos.shape[0]
    zeros = jnp.zeros(n, swarm.pos.dtype)
    return RLState(
        swarm=swarm,
        obs=spec.observe(params, swarm),
        steps=jnp.zeros((), jnp.int32),
        key=key,
        reward=zeros,
        valid=jnp.zeros(n, bool),
        member_done=jnp.zeros(n, bool),
        done=jnp.zeros((), bool),
        truncated=jnp.zeros((), bool),
        start=start,
        start_obs=spec.observe(params, start),
        overflow=_overflowed(swarm),
    )


def _overflowed(swarm: SwarmState) -> jax.Array:
    if swarm.neighbours is None:
        return jnp.zeros((), bool)
    return jnp.any(swarm.neighbours.overflow)


def refresh_start(params: EnvParams, state: RLState, cfg: RLConfig) -> RLState:
    """Draw a new prepared start for the next episode."""
    key, k_next = jax.random.split(state.key)
    start = start_state(params, k_next, cfg)
    return state.replace(key=key, start=start, start_obs=cfg.approach.observe(params, start))


def member_rewards(
    before: SwarmState,
    after: SwarmState,
    kinds: jax.Array,
    params: EnvParams | None = None,
    reward=rewards.spec5_reward,
) -> tuple[jax.Array, jax.Array]:
    """Rewards [N] of ``reward`` (SPEC 5's by default), 0 where not valid, and the valid mask [N] of one step."""
    valid = neighbours.alive_members(before.alive)
    r = reward(before, after, kinds, params)
    return jnp.where(valid, r, 0.0).astype(before.pos.dtype), valid


def truncation(swarm: SwarmState, steps: jax.Array, cfg: RLConfig, params: EnvParams | None = None) -> jax.Array:
    """The run's truncation (SPEC 5's: fewer than half the drones alive), the
    approach's own rule (movement vector II: a mean leader distance of the
    alive members above 50) and the time limit."""
    out = cfg.truncation(params, swarm)
    if cfg.approach.truncation is not None:
        out = out | cfg.approach.truncation(params, swarm)
    if cfg.episode_length:
        out = out | (steps >= cfg.episode_length)
    return out


class StepOut(NamedTuple):
    """One swarm's step without reset (:func:`step_env`).

    Attributes:
      state: the swarm after the step.
      kinds: [N] int8 removal kinds of the step.
      reward: [N] the run's reward, 0 where not ``valid`` (unscaled).
      valid: [N] members alive before the step.
      obs: [N, obs] (or [1, obs]) the observation of ``state``.
      terminated: the episode ended: the leader was removed, or (``path_end``
        ``"termination"``) its path is used up.
      truncated: the run's truncation, the approach's, the time limit or
        (``path_end`` ``"truncation"``) the path's end; never with ``terminated``.
      member_done: [N] a valid member's own trajectory ended (removed, or terminated).
    """

    state: SwarmState
    kinds: jax.Array
    reward: jax.Array
    valid: jax.Array
    obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    member_done: jax.Array


def step_env(params: EnvParams, swarm: SwarmState, steps: jax.Array, action: jax.Array, cfg: RLConfig) -> StepOut:
    """One step of one swarm, no reset (gymnax's ``step_env``): steer by
    ``cfg.approach``, :func:`jaxflock.sim.update.advance`, rewards and episode
    ends. The trainer (:func:`step`), the brax adapter and every interop
    adapter step through it, so they end episodes alike for the same ``cfg``.

    Args:
      steps: steps flown in this episode before this one (int32).
      action: [N, A] per-drone actions in the approach's box ([1, A] central).
    """
    spec = cfg.approach
    # the user's functions, once per trace on one swarm's shapes: one line, not a failure inside XLA
    function_checks.check_approach(spec, params, swarm)
    function_checks.check_reward(cfg.reward, cfg.truncation, params, swarm)
    after, kinds = update.advance(params, swarm, approaches.Steering(spec, params, action))
    reward, valid = member_rewards(swarm, after, kinds, params, cfg.reward)
    terminated = after.done
    if cfg.path_end == "truncation":  # only the leader's removal terminates; the path's end is a time limit
        terminated = after.done & ~after.alive[0]
    truncated = (truncation(after, steps + 1, cfg, params) | after.done) & ~terminated
    member_done = valid & ((kinds != dynamics.NONE) | terminated)
    return StepOut(after, kinds, reward, valid, spec.observe(params, after), terminated, truncated, member_done)


def step(params: EnvParams, state: RLState, action: jax.Array, cfg: RLConfig) -> RLState:
    """:func:`step_env`, and an episode that ends replaced by the prepared start (auto-reset).

    Args:
      action: [N, A] per-drone actions in the approach's box ([1, A] central).
    """
    out = step_env(params, state.swarm, state.steps, action, cfg)
    done = out.terminated | out.truncated
    swarm = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), state.start, out.state)
    obs = jnp.where(done, state.start_obs, out.obs)
    return state.replace(
        swarm=swarm,
        obs=obs,
        steps=jnp.where(done, 0, state.steps + 1),
        reward=out.reward,
        valid=out.valid,
        member_done=out.member_done,
        done=done,
        truncated=out.truncated,
        overflow=state.overflow | _overflowed(out.state),
    )
