"""PettingZoo adapter: one swarm as a ``pettingzoo.ParallelEnv``.

The agents are the members, ``drone_1`` .. ``drone_{N-1}`` (row ``i`` of the
swarm); the leader (row 0) is part of the environment, steered by its path.
Each step is one jitted call (:func:`jaxflock.learning.training_env.step_env`:
the approach's steering, one :func:`jaxflock.sim.dynamics.step`, SPEC 5
rewards, episode ends), compiled once per configuration.

Episode ends, per agent: a removed member gets its final (penalty) reward and
``terminations[agent] = True`` at the step JAX removes it, and leaves
``agents``; all live agents are terminated when the leader is removed, and
truncated by SPEC 5 truncation (fewer than half the drones alive; the
approach's own rule), the time limit ``episode_length`` or the end of the
path. The dicts a step returns hold the agents that were live before it.
"""

from __future__ import annotations

import gymnasium
import jax
import numpy as np
from pettingzoo import ParallelEnv

from ..learning import rewards, training_env
from ..sim import dynamics
from ..sim.dynamics import SwarmState
from ..sim.rules import DEFAULT, Rules
from ..sim.scene import Scene
from ..task import approaches
from .common import (
    RENDER_MODES,
    action_box,
    check_action,
    check_render_mode,
    check_seed,
    compiled,
    episode_config,
    key_from,
    observation_box,
    render_frame,
    reward_scaling_of,
    single_params,
)


class FlockParallelEnv(ParallelEnv):
    """One swarm of N drones, N - 1 learning agents (per-drone approaches).

    Observations: float32 [obs] per agent (the approach's row; see
    ``docs/observations.md``). Actions: float32 [action_size] per agent in
    the approach's box (vector1/vector2: a direction in [-1, 1]^3, units
    free, normalised; weights: 5 boids weights in [1e-4, 1]). Rewards: SPEC
    5's per member by default (-500 floor/obstacle, -1000 drone, else
    ``20 - |p_L - p_i|`` in units), times ``reward_scaling``.

    Args:
      approach: a per-drone :class:`~jaxflock.task.approaches.Approach` value or a
        registered name.
      scene: a :class:`~jaxflock.sim.scene.Scene` (default ``Scene.reference(750)``).
      path: a shipped path name, a path file or a ``LeaderPath``.
      reward: a reward function value (or a registered name).
      episode_length: time limit in steps (0: none).
      random_starts: start each episode at a random step of the path with the
        members at random offsets around the leader, drawn from ``seed``;
        else the scene's layout at the path start.
      render_mode: None or ``"rgb_array"``.
      rules: the rule set (:class:`~jaxflock.sim.rules.Rules`; SPEC 3's by default,
        ``Rules.paper()`` SPEC 7's).
    """

    metadata = {"name": "jaxflock_v0", "render_modes": RENDER_MODES, "is_parallelizable": True}

    def __init__(
        self,
        approach="vector1",
        scene: Scene | None = None,
        path="test",
        reward=rewards.spec5_reward,
        episode_length: int = 1000,
        random_starts: bool = True,
        render_mode: str | None = None,
        reward_scaling: float = 1.0,
        rules: Rules = DEFAULT,
    ):
        spec = approaches.get(approach)
        if not spec.per_drone:
            raise ValueError(f"FlockParallelEnv needs a per-drone approach, got {spec.name!r} (one per swarm)")
        self.cfg = episode_config(spec, reward, episode_length, random_starts)
        self.reward_scaling = reward_scaling_of(reward_scaling)
        self.approach = spec
        self.params = single_params(scene, path, rules)
        training_env.check_starts(self.cfg, self.params)
        self.render_mode = check_render_mode(render_mode)
        n = self.params.n_drones
        self.possible_agents = [f"drone_{i}" for i in range(1, n)]
        self.agents: list[str] = []
        self._index = {name: i for i, name in enumerate(self.possible_agents, start=1)}
        # pettingzoo requires the same space object on every call (seeding acts on it)
        self.observation_spaces = {a: observation_box(spec.obs_size) for a in self.possible_agents}
        self.action_spaces = {a: action_box(spec) for a in self.possible_agents}
        self._reset_fn, self._step_fn, self._observe_fn = compiled(self.cfg, self.reward_scaling)
        self._rng: np.random.Generator | None = None
        self.swarm: SwarmState | None = None
        self.steps = 0
        self._obs: np.ndarray | None = None

    # ------------------------------------------------------------- spaces
    def _known(self, agent) -> str:
        if agent not in self._index:
            raise ValueError(f"unknown agent {agent!r}: the agents are drone_1 .. drone_{len(self.possible_agents)}")
        return agent

    def observation_space(self, agent) -> gymnasium.spaces.Box:
        return self.observation_spaces[self._known(agent)]

    def action_space(self, agent) -> gymnasium.spaces.Box:
        return self.action_spaces[self._known(agent)]

    # ---------------------------------------------------------- episodes
    def reset(self, seed: int | None = None, options: dict | None = None):
        """A new episode; the same ``seed`` gives the same start (``seed=None``
        continues the generator of the last seed). Returns (obs, infos)."""
        if seed is not None or self._rng is None:
            self._rng = np.random.default_rng(check_seed(seed))
        state, obs = self._reset_fn(self.params, key_from(self._rng))
        self._set(state, obs, 0)
        return self._observations(self.agents), {a: {} for a in self.agents}

    def set_state(self, state: SwarmState, steps: int = 0) -> None:
        """Continue from ``state`` (a documented hook for tests and custom
        starts, e.g. from :func:`jaxflock.sim.dynamics.make_state`), as if
        ``steps`` steps of the episode had been flown; the live agents are its
        alive members (none if it is done)."""
        if not isinstance(state, SwarmState):
            raise ValueError(f"set_state takes a SwarmState, got {type(state).__name__}")
        if tuple(state.pos.shape) != (self.params.n_drones, 3):
            raise ValueError(f"state.pos must have shape ({self.params.n_drones}, 3), got {tuple(state.pos.shape)}")
        self._set(state, self._observe_fn(self.params, state), int(steps))

    def _set(self, state: SwarmState, obs, steps: int) -> None:
        alive, done, obs = jax.device_get((state.alive, state.done, obs))
        self.swarm, self.steps, self._obs = state, steps, np.asarray(obs, np.float32)
        self.agents = [] if done else [a for a in self.possible_agents if alive[self._index[a]]]

    def _observations(self, agents) -> dict[str, np.ndarray]:
        return {a: self._obs[self._index[a]] for a in agents}

    def _actions(self, actions) -> np.ndarray:
        """The [N, A] action array of a step (zero rows: the leader, removed drones)."""
        if not isinstance(actions, dict):
            raise ValueError(f"actions must be a dict agent -> action, got {type(actions).__name__}")
        live = set(self.agents)
        for agent in actions:
            self._known(agent)
            if agent not in live:
                raise ValueError(f"agent {agent!r} is not live (removed, or the episode ended): give no action for it")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for live agent(s) {', '.join(missing)}")
        full = np.zeros((self.params.n_drones, self.approach.action_size), self.params.speed.dtype)
        for agent, value in actions.items():
            full[self._index[agent]] = check_action(f"action of {agent}", value, self.action_spaces[agent])
        return full

    def step(self, actions: dict):
        """One step. Returns (observations, rewards, terminations,
        truncations, infos), each keyed by the agents live before the step;
        ``infos[agent]["removal"]`` is ``"none"``, ``"floor"``,
        ``"obstacle"`` or ``"drone"``."""
        if not self.agents:
            raise ValueError("the episode has ended (or not started): call reset() first")
        full = self._actions(actions)
        out = self._step_fn(self.params, self.swarm, np.int32(self.steps), full)
        self.swarm, self.steps = out.state, self.steps + 1
        obs, reward, kinds, lost, truncated = jax.device_get(
            (out.obs, out.reward, out.kinds, out.terminated, out.truncated)
        )
        self._obs = np.asarray(obs, np.float32)
        before = list(self.agents)
        terms, truncs, rews, infos = {}, {}, {}, {}
        for a in before:
            i = self._index[a]
            terms[a] = bool(lost) or bool(kinds[i] != dynamics.NONE)
            truncs[a] = bool(truncated) and not terms[a]
            rews[a] = float(reward[i])
            infos[a] = {"removal": dynamics.KIND_NAMES[int(kinds[i])]}
        self.agents = [a for a in before if not (terms[a] or truncs[a])]
        return self._observations(before), rews, terms, truncs, infos

    def render(self):
        """An RGB frame (uint8 [480, 480, 3]) of the swarm around the leader,
        when ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() needs render_mode='rgb_array' at construction")
            return None
        if self.swarm is None:
            raise ValueError("nothing to render: call reset() first")
        return render_frame(self.params, self.swarm)

    def close(self):
        pass
