"""One swarm as a jaxmarl ``MultiAgentEnv`` (SPEC 3 dynamics, SPEC 5 signals).

The agents are the members ``drone_1 .. drone_{N-1}``; the leader (drone 0)
is part of the environment and flies its path. Every agent observes its row of
the approach's observation (``[obs_size]`` float32, zero once it is removed)
and acts in the approach's box (``[action_size]``). One step is
:func:`jaxflock.sim.dynamics.step` on the directions the approach's ``steer``
makes of the actions, so a rollout through this interface is the rollout of
:class:`jaxflock.FlockEnv` under the same policy, bit for bit (given actions
computed as FlockEnv computes them: the policy on the [N, obs] rows). Under
``jax_enable_x64`` the dynamics run in float64 and observations are cast.

Per step and agent: ``rewards[a]`` is the run's reward (SPEC 5's by default:
-500 for an obstacle or the floor, -1000 for a drone, the leader included,
else ``20 - |p_L - p_i|`` in world units; 0 once removed); ``dones[a]`` is True
from the agent's removal on, and for everyone when the episode ends:
termination (the path used up, or the leader hit something; SPEC 3.7) or
truncation (SPEC 5's rule, the approach's own rule, ``episode_length``).
``infos`` holds ``terminated`` and ``truncated`` (scalars) and ``removal_kind``
([N - 1] int8, :data:`jaxflock.sim.dynamics.KIND_NAMES`). Auto-reset is jaxmarl's
own ``step``; ``step_env`` never resets.

Everything is pure and jittable; vmap ``reset`` over keys and ``step_env`` /
``step`` over states. Malformed calls (a missing or unknown agent, an action
of the wrong shape) raise a one-line ValueError at trace time, before any
simulation is traced (shapes are static). Actions given as concrete arrays
(a call outside jit) are also checked on their values: NaN, inf or outside the
box is a ValueError. Inside a trace values are unknown: a NaN action keeps
that drone's direction (SPEC 3.4) and the approach's steer clips an action
outside its box.

Example::

    env = FlockMultiAgentEnv(Scene.reference(750), "test", approach="vector1")
    key, k_reset, k_act, k_step = jax.random.split(jax.random.PRNGKey(0), 4)
    obs, state = env.reset(k_reset)
    keys = jax.random.split(k_act, env.num_agents)
    actions = {a: env.action_space(a).sample(k) for a, k in zip(env.agents, keys)}
    obs, state, rewards, dones, infos = env.step(k_step, state, actions)
"""

from __future__ import annotations

import contextlib
import io
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# jaxmarl's package import prints two lines about optional environments; keep them out of our output
with contextlib.redirect_stdout(io.StringIO()):
    from jaxmarl.environments import spaces
    from jaxmarl.environments.multi_agent_env import MultiAgentEnv, State

from ..learning import rewards, training_env
from ..sim.dynamics import EnvParams, SwarmState
from ..sim.params import DEFAULT_CELL_SIZE, build_params
from ..sim.paths import LeaderPath
from ..sim.rules import DEFAULT, Rules, check_rules
from ..sim.scene import Scene
from ..task import approaches

OBS_DTYPE = jnp.float32


def _shape_dtype(x):
    """Static shape and dtype of an array, a tracer or a nested list (dtype None if it is no array)."""
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        try:
            x = np.asarray(x)
        except (TypeError, ValueError):
            return None, None
    return tuple(x.shape), x.dtype


def _check_values(agent: str, action, spec) -> None:
    """A concrete action's values: finite and inside the approach's box, or one
    ValueError naming the agent. Inside a trace (jit, vmap, scan) the values are
    not known: there a NaN row keeps the drone's direction (SPEC 3.4) and the
    approach's ``steer`` clips what lies outside its box (docs/interop.md)."""
    if isinstance(action, jax.core.Tracer):
        return
    a = np.asarray(action, np.float64)
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise ValueError(f"action of agent {agent!r} is {a.tolist()}: actions must be finite")
    a32 = a.astype(np.float32)  # compared in float32, as the box is
    if np.any((a32 < np.float32(spec.action_low)) | (a32 > np.float32(spec.action_high))):
        raise ValueError(
            f"action of agent {agent!r} = {a.tolist()} lies outside the action box "
            f"[{spec.action_low:g}, {spec.action_high:g}] ({spec.name})"
        )


def _opaque(params: EnvParams) -> EnvParams:
    """``params`` hidden from XLA's constant folding.

    Inside a caller's jit the environment's params are constants; XLA would
    then evaluate the parts that depend on them alone (a reset's principle
    vectors, say) at compile time, summing in another order than the compiled
    step does, and the result would differ from FlockEnv's (which takes params
    as arguments) in the last bit.
    """
    return jax.lax.optimization_barrier(params)


@struct.dataclass
class FlockState(State):
    """jaxmarl state of one swarm.

    Attributes:
      done: bool, the episode ended at the last step (terminated or truncated).
      step: int32, steps since the episode started.
      swarm: the dynamics state (positions [N, 3] in world units, ...).
    """

    swarm: SwarmState


class FlockMultiAgentEnv(MultiAgentEnv):
    """The members of one swarm as jaxmarl agents.

    Args:
      source: an :class:`EnvParams` of one swarm, or a :class:`Scene` (built
        with ``path`` and ``cell_size``).
      path: the leader's path when ``source`` is a scene (shipped name, file
        or :class:`LeaderPath`).
      approach: a per-drone :class:`~jaxflock.task.approaches.Approach` or its
        registered name (not boids, which has nothing to act on).
      reward: ``(before, after, kinds, params) -> [N]`` or a registered name.
      episode_length: truncate after this many steps (0: no limit).
      random_starts: start at a random step of the path with random member
        offsets (``start_box``, units, per axis); else at the path start in
        the scene's layout (what ``FlockEnv.reset()`` gives).
      truncation: ``(params, state) -> bool`` or a registered name (SPEC 5's).
      min_remaining: a random start leaves at least this many path steps.
      rules: the rule set when ``source`` is a scene (:class:`~jaxflock.sim.rules.Rules`
        or its name; default SPEC 3's); an ``EnvParams`` carries its own, and a
        different one given with it is refused.
    """

    def __init__(
        self,
        source: EnvParams | Scene,
        path: str | LeaderPath = "test",
        approach: approaches.Approach | str = "vector1",
        reward=rewards.spec5_reward,
        episode_length: int = 1000,
        random_starts: bool = True,
        *,
        truncation=rewards.spec5_truncation,
        min_remaining: int = 500,
        start_box: tuple[float, float, float] = (10.0, 10.0, 2.5),
        cell_size: float = DEFAULT_CELL_SIZE,
        rules: Rules | str | None = None,
    ):
        spec = approaches.get(approach)
        if not spec.per_drone:
            raise ValueError(
                f"approach {spec.name!r} acts for the whole swarm; jaxmarl agents need a per-drone approach"
            )
        for name, value in (("episode_length", episode_length), ("min_remaining", min_remaining)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        if not isinstance(random_starts, bool):
            raise ValueError(f"random_starts must be True or False, got {random_starts!r}")
        if isinstance(source, Scene):
            params = build_params(source, LeaderPath.load(path), cell_size, rules=DEFAULT if rules is None else rules)
        elif isinstance(source, EnvParams):
            params = source
            if rules is not None and check_rules(rules) != params.rules:
                raise ValueError(
                    f"rules {check_rules(rules).name!r} given with parameters built under {params.rules.name!r}: "
                    "build the parameters under the rules you want (build_params(..., rules=...))"
                )
        else:
            raise ValueError(f"source must be an EnvParams or a Scene, got {type(source).__name__}")
        if params.starts.ndim != 2:
            raise ValueError(
                f"params hold {params.starts.shape[0]} swarms; this environment is one swarm (vmap it over keys)"
            )
        self.params = params
        self.cfg = training_env.RLConfig(
            approach=spec,
            random_starts=random_starts,
            min_remaining=min_remaining,
            episode_length=episode_length,
            start_box=tuple(start_box),
            reward=reward,
            truncation=truncation,
        )
        self.approach = spec
        self.n_drones = params.n_drones
        super().__init__(num_agents=self.n_drones - 1)
        self.agents = [f"drone_{i}" for i in range(1, self.n_drones)]
        obs_box = spaces.Box(-jnp.inf, jnp.inf, (spec.obs_size,), OBS_DTYPE)
        act_box = spaces.Box(spec.action_low, spec.action_high, (spec.action_size,), OBS_DTYPE)
        self.observation_spaces = {a: obs_box for a in self.agents}
        self.action_spaces = {a: act_box for a in self.agents}
        self._reset_fn = jax.jit(self._reset_pure)
        self._step_fn = jax.jit(self._step_pure)

    @property
    def name(self) -> str:
        return f"jaxflock-{self.approach.name}"

    @property
    def agent_classes(self) -> dict:
        return {"member": list(self.agents)}

    # ------------------------------------------------------------ checks
    def _check_key(self, key) -> None:
        shape, dtype = _shape_dtype(key)
        typed = dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key)
        if not (typed and shape == ()) and not (shape == (2,) and dtype == jnp.uint32):
            raise ValueError(f"key must be one PRNG key (jax.random.PRNGKey or jax.random.key), got {dtype}{shape}")

    def _check_state(self, state) -> None:
        if not isinstance(state, FlockState):
            raise ValueError(f"state must be a FlockState from this environment's reset, got {type(state).__name__}")
        if jnp.shape(state.swarm.pos) != (self.n_drones, 3):
            raise ValueError(
                f"state holds positions of shape {jnp.shape(state.swarm.pos)}, expected ({self.n_drones}, 3) "
                "(one swarm; vmap over environments)"
            )

    def _check_actions(self, actions) -> None:
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict keyed by agent name, got {type(actions).__name__}")
        want = (self.approach.action_size,)
        unknown = [a for a in actions if a not in self.action_spaces]
        if unknown:
            raise ValueError(
                f"actions name unknown agent {unknown[0]!r}; agents are drone_1 .. drone_{self.num_agents}"
            )
        for a in self.agents:
            if a not in actions:
                raise ValueError(
                    f"actions has no entry for agent {a!r} (one per agent: drone_1 .. drone_{self.num_agents})"
                )
            shape, dtype = _shape_dtype(actions[a])
            if shape != want:
                raise ValueError(f"action of agent {a!r} has shape {shape}, expected {want} ({self.approach.name})")
            if dtype is None or not (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer)):
                raise ValueError(f"action of agent {a!r} has dtype {dtype}, expected a number type")
            _check_values(a, actions[a], self.approach)

    # ------------------------------------------------------------- jaxmarl API
    def reset(self, key: jax.Array) -> tuple[dict, FlockState]:
        """A new episode: observations ``{agent: [obs_size] float32}`` and the state."""
        self._check_key(key)
        return self._reset_fn(self.params, key)

    def step(self, key, state: FlockState, actions: dict, reset_state: FlockState | None = None):
        """jaxmarl's step: :meth:`step_env`, then a reset where the episode ended."""
        self._check_key(key)
        self._check_state(state)
        self._check_actions(actions)
        return MultiAgentEnv.step(self, key, state, actions, reset_state)

    def step_env(self, key, state: FlockState, actions: dict):
        """One step, no reset.

        Args:
          key: PRNG key (unused: the dynamics are deterministic).
          state: the state at step t.
          actions: ``{agent: [action_size]}`` in the approach's box.
        Returns:
          ``(obs, state, rewards, dones, infos)``; ``dones`` has ``"__all__"``.
        """
        self._check_state(state)
        self._check_actions(actions)
        return self._step_fn(self.params, state, {a: actions[a] for a in self.agents})

    def get_obs(self, state: FlockState) -> dict:
        """``{agent: [obs_size] float32}``, zero for removed agents."""
        return self._obs_dict(self.params, state.swarm)

    def get_avail_actions(self, state: FlockState) -> dict:
        """``{agent: [action_size] bool}``: True while the agent is alive (continuous actions)."""
        alive = state.swarm.alive
        return {a: jnp.broadcast_to(alive[i + 1], (self.approach.action_size,)) for i, a in enumerate(self.agents)}

    # ------------------------------------------------------------ pure parts
    def _obs_dict(self, params: EnvParams, swarm: SwarmState) -> dict:
        obs = self.approach.observe(_opaque(params), swarm).astype(OBS_DTYPE)
        return {a: obs[i + 1] for i, a in enumerate(self.agents)}

    def _reset_pure(self, params: EnvParams, key: jax.Array):
        params = _opaque(params)
        swarm = training_env.start_state(params, key, self.cfg)
        state = FlockState(done=jnp.zeros((), bool), step=jnp.zeros((), jnp.int32), swarm=swarm)
        return self._obs_dict(params, swarm), state

    def _step_pure(self, params: EnvParams, state: FlockState, actions: dict):
        params = _opaque(params)
        before = state.swarm
        act = jnp.stack([jnp.asarray(actions[a]) for a in self.agents])
        act = jnp.concatenate([jnp.zeros_like(act[:1]), act])  # the leader's row: the path steers it
        out = training_env.step_env(params, before, state.step, act, self.cfg)  # the trainer's own step
        after, kinds, reward = out.state, out.kinds, out.reward
        steps = state.step + 1
        terminated, truncated = out.terminated, out.truncated
        done = terminated | truncated
        gone = ~after.alive | done
        rewards_ = {a: reward[i + 1] for i, a in enumerate(self.agents)}
        dones = {a: gone[i + 1] for i, a in enumerate(self.agents)}
        dones["__all__"] = done
        infos = {"terminated": terminated, "truncated": truncated, "removal_kind": kinds[1:]}
        new = FlockState(done=done, step=steps, swarm=after)
        obs = out.obs.astype(OBS_DTYPE)
        return {a: obs[i + 1] for i, a in enumerate(self.agents)}, new, rewards_, dones, infos
