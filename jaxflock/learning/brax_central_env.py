"""The centralised-weights approach as a ``brax.envs.Env``, for
``brax.training.agents.ppo.train`` unchanged.

One observation per swarm (the ``central`` layout of
:mod:`jaxflock.task.approaches`), one action per swarm: five numbers in [-1, 1]
(brax's tanh policy) mapped to the weights' box [1e-4, 1]. The reward is the
mean SPEC 5 reward of the members alive before the step; the episode ends on
termination or SPEC truncation (brax's own wrappers add the time limit and
the resets).

Each environment draws its scene and path from a pool (a training set) at
reset and keeps its parameters in ``state.info["params"]``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State

from ..sim import neighbours
from ..sim.dynamics import EnvParams
from ..task import approaches
from . import training_env
from .networks import to_action_box


class CentralFlockEnv(Env):
    """Args:
    pool: stacked [P, ...] environment parameters (e.g. a training set's slots).
    cfg: episode rules; ``cfg.approach`` must be one per swarm (``per_drone``
      false: the centralised approach, or a user's).
    reward_scaling: factor on the swarm's reward (the trainer's, applied after
      the members' mean).
    """

    def __init__(self, pool: EnvParams, cfg: training_env.RLConfig | None = None, reward_scaling: float = 1.0):
        self.cfg = cfg or training_env.RLConfig(approach=approaches.CENTRAL)
        self.reward_scaling = float(reward_scaling)
        if self.cfg.approach.per_drone:
            raise ValueError(
                f"CentralFlockEnv is for an approach with one action per swarm, got "
                f"{self.cfg.approach.name!r} (per drone)"
            )
        self.pool = pool
        self.pool_size = int(pool.starts.shape[0])
        self.spec = self.cfg.approach
        # brax's EpisodeWrapper adds the time limit, and the reward is scaled after the
        # swarm's mean: the step itself runs with neither
        self._step_cfg = dataclasses.replace(self.cfg, episode_length=0)

    @property
    def observation_size(self) -> int:
        return self.spec.obs_size

    @property
    def action_size(self) -> int:
        return self.spec.action_size

    @property
    def backend(self) -> str:
        return "jaxflock"

    def _params(self, index):
        return jax.tree_util.tree_map(lambda x: x[index], self.pool)

    def reset(self, rng: jax.Array) -> State:
        k_pick, k_start = jax.random.split(rng)
        index = jax.random.randint(k_pick, (), 0, self.pool_size)
        params = self._params(index)
        swarm = training_env.start_state(params, k_start, self.cfg)
        obs = self.spec.observe(params, swarm)[0]
        zero = jnp.zeros((), obs.dtype)
        metrics = {"alive_fraction": jnp.ones((), obs.dtype), "removed": zero}
        return State(
            pipeline_state=swarm,
            obs=obs,
            reward=zero,
            done=zero,
            metrics=metrics,
            info={"params": params, "steps": jnp.zeros((), jnp.int32)},
        )

    def step(self, state: State, action: jax.Array) -> State:
        params = state.info["params"]
        before = state.pipeline_state
        weights = to_action_box(self.spec, jnp.clip(action, -1.0, 1.0))[None, :]
        out = training_env.step_env(params, before, state.info["steps"], weights, self._step_cfg)
        after, kinds, valid = out.state, out.kinds, out.valid
        # the swarm's reward: the members' mean, scaled after the mean (as brax's reward_scaling would)
        reward = jnp.sum(out.reward) / jnp.maximum(jnp.sum(valid), 1) * self.reward_scaling
        steps = state.info["steps"] + 1
        done = out.terminated | out.truncated
        members = neighbours.alive_members(after.alive)
        n = after.pos.shape[0]
        metrics = dict(
            state.metrics, alive_fraction=jnp.sum(members) / (n - 1), removed=jnp.sum(kinds != 0).astype(reward.dtype)
        )  # keep keys wrappers added
        info = dict(state.info, steps=steps)
        return state.replace(
            pipeline_state=after,
            obs=out.obs[0],
            reward=reward,
            done=done.astype(reward.dtype),
            metrics=metrics,
            info=info,
        )
