"""Gymnasium adapters: :class:`FlockCentralEnv` (one swarm, one action per
swarm) and :class:`FlockVectorEnv` (E swarms x (N - 1) member slots, for
per-drone trainers), and the single-swarm core the PettingZoo adapter shares:
the maths is the trainer's own jitted step
(:func:`jaxflock.learning.training_env.step_env`, through :mod:`.common`), the
classes a thin host layer.

Episode ends (all adapters): **terminated** for all members when the leader
is removed (floor or obstacle), for one member when it is removed (SPEC 5
reward -500 floor/obstacle, -1000 drone); **truncated** by
:func:`jaxflock.learning.training_env.truncation` (SPEC 5's rule, the
approach's own, the time limit ``episode_length``) and at the end of the
path (the swarm could fly on; ``training_env`` counts it as a termination, as SPEC 5
says, unless ``RLConfig.path_end="truncation"``, docs/peer_trainer.md).

``FlockVectorEnv`` autoreset is gymnasium's ``AutoresetMode.SAME_STEP``
(``metadata["autoreset_mode"]``). Slot ``k = e * (N - 1) + (i - 1)`` is
member ``i`` of swarm ``e``; one ``step`` is one jitted, vmapped device call:

- when swarm ``e``'s episode ends (termination or truncation), every slot of
  it reports ``terminated`` or ``truncated`` True in that step, the returned
  observation is the first one of the swarm's next episode and the last one
  is ``infos["final_obs"][k]`` (an object array, None elsewhere) with
  ``infos["_final_obs"]`` the mask (gymnasium 1.x's names);
- a member removed while its swarm flies on reports ``terminated=True`` with
  its final (penalty) reward at the removal step (``_final_obs`` True, its
  final observation is the zero row of a removed drone); from then until its
  swarm resets it is a **dead slot** ("black death", as SuperSuit's
  ``black_death_v3``): zero observation, reward 0, terminated and truncated
  False, its action ignored, ``infos["alive"][k]`` False;
- ``infos["alive"]`` (bool [num_envs]): the slot's member is alive in the
  returned observation (True again after its swarm reset);
  ``infos["removal_kind"]`` (int8 [num_envs]): the slot's removal at this
  step (``jaxflock.sim.dynamics.NONE/FLOOR/OBSTACLE/DRONE``).
"""

from __future__ import annotations

import functools
from typing import Sequence

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..learning import rewards, training_env
from ..sim import dynamics
from ..sim.dynamics import SwarmState
from ..sim.params import build_params
from ..sim.paths import LeaderPath
from ..sim.rules import DEFAULT, Rules
from ..sim.scene import Scene, check_count
from ..task import approaches
from .common import (  # noqa: F401 (re-exported: the adapters' shared core)
    RENDER_MODES,
    _start,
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
    swarm_step,
)


# ------------------------------------------------------------ central env
class FlockCentralEnv(gymnasium.Env):
    """One swarm with a per-swarm approach (``"central"`` or a user's
    ``Approach`` with ``per_drone=False``).

    Observation: the approach's one row (float32 [obs]). Action: one
    [action_size] vector in the approach's own box (``central``: 5 boids
    weights in [1e-4, 1]; unlike the brax adapter there is no [-1, 1] map).
    Reward: the mean reward of the members alive before the step (0 if
    none). Episode ends as in the module docstring. Arguments as
    :class:`~jaxflock.interop.pettingzoo_env.FlockParallelEnv`'s.
    """

    metadata = {"render_modes": RENDER_MODES, "render_fps": 30}

    def __init__(
        self,
        approach="central",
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
        if spec.per_drone:
            raise ValueError(f"FlockCentralEnv needs a per-swarm approach, got {spec.name!r} (per drone)")
        self.cfg = episode_config(spec, reward, episode_length, random_starts)
        self.reward_scaling = reward_scaling_of(reward_scaling)
        self.approach = spec
        self.params = single_params(scene, path, rules)
        training_env.check_starts(self.cfg, self.params)
        self.observation_space = observation_box(spec.obs_size)
        self.action_space = action_box(spec)
        self.render_mode = check_render_mode(render_mode)
        self._reset_fn, self._step_fn, _ = compiled(self.cfg, self.reward_scaling)
        self.swarm: SwarmState | None = None
        self.steps = 0
        self._over = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """A new episode; the same ``seed`` gives the same start. Returns (obs [obs] float32, {})."""
        super().reset(seed=check_seed(seed))
        self.swarm, obs = self._reset_fn(self.params, key_from(self.np_random))
        self.steps, self._over = 0, False
        return np.asarray(obs[0], np.float32), {}

    def step(self, action):
        """Returns (obs, reward, terminated, truncated, info) with info's
        ``alive_fraction`` (members alive / (N - 1)) and ``removed`` (this step)."""
        if self._over:
            raise ValueError("the episode has ended (or not started): call reset() first")
        a = check_action("action", action, self.action_space)
        dtype = self.params.speed.dtype
        out = self._step_fn(self.params, self.swarm, np.int32(self.steps), np.asarray(a[None, :], dtype))
        self.swarm, self.steps = out.state, self.steps + 1
        kinds, reward, valid, obs, lost, trunc, alive = jax.device_get(
            (out.kinds, out.reward, out.valid, out.obs, out.terminated, out.truncated, out.state.alive)
        )
        terminated, truncated = bool(lost), bool(trunc)
        self._over = terminated or truncated
        info = {"alive_fraction": float(alive[1:].mean()), "removed": int(np.sum(kinds != dynamics.NONE))}
        mean = float(np.sum(reward) / max(int(np.sum(valid)), 1))
        return np.asarray(obs[0], np.float32), mean, terminated, truncated, info

    def render(self):
        """An RGB frame (uint8 [480, 480, 3]) of the swarm, when ``render_mode="rgb_array"``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() needs render_mode='rgb_array' at construction")
            return None
        if self.swarm is None:
            raise ValueError("nothing to render: call reset() first")
        return render_frame(self.params, self.swarm)


# ------------------------------------------------------------- vector env
def _vector_step(cfg, reward_scaling, params, states, steps, starts, start_obs, actions):
    def one(p, state, n, start, first_obs, action):
        out = swarm_step(cfg, reward_scaling, p, state, n, action)
        done = out.terminated | out.truncated
        # SAME_STEP autoreset: an ended swarm continues from its prepared start
        nxt = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), start, out.state)
        obs = jnp.where(done, first_obs, out.obs)
        return out, nxt, obs, jnp.where(done, 0, n + 1), done

    return jax.vmap(one)(params, states, steps, starts, start_obs, actions)


def _vector_draw(cfg, params, keys):
    """A start state and its obs per swarm, drawn from its key; the keys advanced."""

    def one(p, key):
        key, k_start = jax.random.split(key)
        return _start(cfg, p, k_start) + (key,)

    return jax.vmap(one)(params, keys)


def _vector_refresh(cfg, params, keys, starts, start_obs, mask):
    """New prepared starts (and their obs) for the swarms in ``mask`` [E]; the others keep theirs."""
    new = _vector_draw(cfg, params, keys)
    pick = lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
    return jax.tree_util.tree_map(pick, new, (starts, start_obs, keys))


@functools.lru_cache(maxsize=None)
def _vector_compiled(cfg, reward_scaling):
    step = functools.partial(_vector_step, cfg, reward_scaling)
    return tuple(
        jax.jit(f) for f in (step, functools.partial(_vector_draw, cfg), functools.partial(_vector_refresh, cfg))
    )


class FlockVectorEnv(VectorEnv):
    """E swarms x (N - 1) member slots, ``num_envs = E * (N - 1)``, for
    per-drone trainers; autoreset and dead slots as in the module docstring.

    Observations float32 [num_envs, obs]; actions [num_envs, A] in the
    approach's box; rewards float64 [num_envs]. ``drone_steps`` counts member
    slot-steps (``num_envs`` per step, dead slots included, as the trainer's do).

    Args:
      num_swarms: E (default 8, or the number of ``scenes``).
      training_set: ``small``/``big``/``combi``: each swarm's scene and path
        from :func:`~jaxflock.learning.training_sets.plan_slots` (seeded by
        ``seed``), ``n_drones`` drones (30 by default); with ``scenes``, their own
        count (another ``n_drones`` is refused).
      scenes, path: explicit scenes (one, repeated E times, or a list of E)
        and a path (one, or a list of E).
      seed: seeds the slot plan and the random starts (``reset(seed=...)`` reseeds the starts).
      Others as :class:`~jaxflock.interop.pettingzoo_env.FlockParallelEnv`'s.
    """

    def __init__(
        self,
        approach="vector1",
        num_swarms: int | None = None,
        training_set: str = "small",
        scenes: Scene | Sequence[Scene] | None = None,
        path=None,
        reward=rewards.spec5_reward,
        episode_length: int = 1000,
        random_starts: bool = True,
        reward_scaling: float = 1.0,
        seed: int = 0,
        n_drones: int | None = None,
        rules: Rules = DEFAULT,
    ):
        from ..learning import training_sets

        spec = approaches.get(approach)
        if not spec.per_drone:
            raise ValueError(f"FlockVectorEnv needs a per-drone approach, got {spec.name!r} (one per swarm)")
        self.cfg = episode_config(spec, reward, episode_length, random_starts)
        self.reward_scaling = reward_scaling_of(reward_scaling)
        self.approach = spec
        seed = check_count("seed", seed)
        num_swarms = None if num_swarms is None else check_count("num_swarms", num_swarms, minimum=1)
        n_drones = None if n_drones is None else check_count("n_drones", n_drones, 2)
        if (scenes is None) != (path is None):
            raise ValueError("give scenes and path together (or neither, for a training set)")
        if scenes is None:
            e = check_count("num_swarms", 8 if num_swarms is None else num_swarms, minimum=1)
            plan = training_sets.plan_slots(training_set, e, seed)
            self.params = training_sets.build_slot_params(plan, n_drones=n_drones or 30, rules=rules)
        else:
            single = isinstance(scenes, Scene)
            scene_list = [scenes] * (num_swarms or 1) if single else list(scenes)
            e = check_count("num_swarms", len(scene_list), minimum=1)
            if num_swarms is not None and num_swarms != e:
                raise ValueError(f"num_swarms={num_swarms!r} but {e} scenes given")
            if any(not isinstance(s, Scene) for s in scene_list):
                raise ValueError("scenes must be jaxflock Scene values")
            if n_drones is not None and any(s.n_drones != n_drones for s in scene_list):
                raise ValueError(
                    f"n_drones={n_drones} but the scenes hold {sorted({s.n_drones for s in scene_list})} drones: "
                    "with scenes given, their own count is used (leave n_drones out)"
                )
            paths = [path] if isinstance(path, (str, LeaderPath)) else list(path)
            self.params = build_params(scene_list, [LeaderPath.load(p) for p in paths], rules=rules)
        training_env.check_starts(self.cfg, self.params)
        self.num_swarms, self.n_drones = e, int(self.params.starts.shape[-2])
        self.members = self.n_drones - 1
        self.num_envs = e * self.members
        self.metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}
        self.render_mode = None
        self.single_observation_space = observation_box(spec.obs_size)
        self.single_action_space = action_box(spec)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._step_fn, self._draw_fn, self._refresh_fn = _vector_compiled(self.cfg, self.reward_scaling)
        self._keys = jax.random.split(jax.random.PRNGKey(seed), e)
        self.states: SwarmState | None = None
        self.drone_steps = 0

    def slot(self, k: int) -> tuple[int, int]:
        """(swarm e, drone i) of slot ``k``."""
        return k // self.members, k % self.members + 1

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Every swarm starts a new episode; returns (obs [num_envs, obs], {"alive", "_alive"})."""
        if seed is not None:
            seed = check_seed(seed)
            super().reset(seed=seed)
            self._keys = jax.random.split(jax.random.PRNGKey(int(seed)), self.num_swarms)
        self.states, obs, self._keys = self._draw_fn(self.params, self._keys)
        self._starts, self._start_obs, self._keys = self._draw_fn(self.params, self._keys)  # the next episode's
        self._steps = jnp.zeros(self.num_swarms, jnp.int32)
        every = np.ones(self.num_envs, bool)
        return self._slots(jax.device_get(obs)).astype(np.float32), {"alive": every, "_alive": every.copy()}

    def _slots(self, x: np.ndarray) -> np.ndarray:
        """Per-drone [E, N, ...] to per-slot [E * (N - 1), ...] (the leader's row dropped)."""
        return x[:, 1:].reshape((self.num_envs,) + x.shape[2:])

    def step(self, actions):
        """One jitted, vmapped step of all swarms; returns (obs, rewards,
        terminated, truncated, infos) as in the module docstring."""
        if self.states is None:
            raise ValueError("call reset() before step()")
        a = check_action("actions", actions, self.action_space, lambda k: "swarm {}, drone {}".format(*self.slot(k)))
        full = np.zeros((self.num_swarms, self.n_drones, self.approach.action_size), self.params.speed.dtype)
        full[:, 1:] = a.reshape(self.num_swarms, self.members, -1)
        out, self.states, obs, self._steps, done = self._step_fn(
            self.params, self.states, self._steps, self._starts, self._start_obs, full
        )
        final_obs, reward, kinds, valid, lost, trunc, done_h, next_alive, obs_h = jax.device_get(
            (out.obs, out.reward, out.kinds, out.valid, out.terminated, out.truncated, done, self.states.alive, obs)
        )
        if done_h.any() and self.cfg.random_starts:  # a fresh prepared start for the swarms that used theirs
            self._starts, self._start_obs, self._keys = self._refresh_fn(
                self.params, self._keys, self._starts, self._start_obs, done
            )
        removed = self._slots(valid & (kinds != dynamics.NONE))
        terminated = removed | np.repeat(lost, self.members)
        truncated = np.repeat(trunc, self.members) & ~terminated
        final = terminated | truncated
        final_rows = self._slots(final_obs).astype(np.float32)
        final_list = np.full(self.num_envs, None, dtype=object)  # gymnasium's layout: None where not final
        for k in np.flatnonzero(final):
            final_list[k] = final_rows[k]
        self.drone_steps += self.num_envs
        every = np.ones(self.num_envs, bool)
        infos = {"alive": self._slots(next_alive), "_alive": every, "removal_kind": self._slots(kinds).astype(np.int8)}
        infos.update(_removal_kind=every, final_obs=final_list, _final_obs=final)
        obs_slots = self._slots(obs_h).astype(np.float32)
        return obs_slots, self._slots(reward).astype(np.float64), terminated, truncated, infos

    def close_extras(self, **kwargs):
        self.states = None
