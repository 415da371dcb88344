"""Stable-Baselines3 on the flock, and SB3 policies back in jaxflock
(optional: ``pip install -e ".[sb3]"``, which pulls torch).

Two directions:

- :class:`SB3VecEnv` (built by :func:`vec_env`): SB3's ``VecEnv`` over a
  :class:`~jaxflock.interop.gymnasium_env.FlockVectorEnv`. One SB3 env row is
  one member slot: ``num_envs = E * (N - 1)`` for E swarms of N drones, slot
  ``k = e * (N - 1) + (i - 1)`` is member ``i`` of swarm ``e`` (one policy for
  every member: parameter sharing). ``reset() -> obs`` float32
  [num_envs, obs]; ``step(actions [num_envs, A]) -> (obs [num_envs, obs],
  rewards float32 [num_envs], dones bool [num_envs], infos)``, ``infos`` a
  list of ``num_envs`` dicts. A slot whose episode ended in the step
  (``dones[k]``) carries ``infos[k]["terminal_observation"]`` (float32 [obs],
  its last observation; ``obs[k]`` is already the first of the next episode,
  or the zero row of a dead slot) and ``infos[k]["TimeLimit.truncated"]``
  (True for a truncation, which SB3 bootstraps with the value of the
  terminal observation; False for a termination). Every other dict is empty.
  Dead slots (a removed member while its swarm flies on) are as in
  ``FlockVectorEnv``: zero observation, reward 0, action ignored.
- :func:`from_sb3` (returning an :class:`SB3Policy`): a trained SB3 ``PPO`` or
  ``A2C`` ``MlpPolicy`` as a jaxflock policy. Its actor MLP's weights are
  copied into a pure-JAX forward pass, with ``VecNormalize``'s observation
  statistics applied first when given, so ``jaxflock.FlockEnv(...).rollout``
  and ``jaxflock.evaluate`` run it (jitted, vmapped).

The policy meets the :class:`~jaxflock.task.policies.Policy` protocol: a
pytree with a static ``approach`` and ``act(obs, key) -> action``, ``obs``
[..., obs] in the approach's layout (``[N, obs]`` per swarm in
``FlockEnv``, the leader's row included and ignored by the approach),
``action`` [..., A] in the approach's box. ``act`` is SB3's deterministic
action, ``model.predict(obs, deterministic=True)`` (on the observations as
``VecNormalize`` hands them to the model): the Gaussian's mean, clipped to the
box; ``key`` is unused. :meth:`SB3Policy.mean` is the
unclipped mean, and :func:`max_abs_difference` compares it with torch's own
forward pass.

Example::

    import jaxflock
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize
    from jaxflock.interop import sb3

    env = VecNormalize(sb3.vec_env("vector1", num_swarms=8, seed=0), norm_reward=False)
    model = PPO("MlpPolicy", env, seed=0).learn(100_000)
    policy = sb3.from_sb3(model, env)
    run = jaxflock.FlockEnv(jaxflock.Scene.reference(750), "test").rollout(policy)
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..task import approaches

_OPTIONAL = ("stable_baselines3", "torch", "gymnasium")
try:
    import torch
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize

    from .gymnasium_env import FlockVectorEnv, check_seed
except ModuleNotFoundError as err:
    missing = (err.name or "").split(".")[0]
    if missing not in _OPTIONAL:
        raise
    raise ImportError(
        f'jaxflock.interop.sb3 needs the optional package {missing!r}: pip install -e ".[sb3]" '
        "(with a CPU build of torch first, e.g. pip install torch==2.13.0, to avoid the CUDA one)"
    ) from None


# ------------------------------------------------------------- the VecEnv
class SB3VecEnv(VecEnv):
    """SB3's ``VecEnv`` over one :class:`FlockVectorEnv` (``.vec``); shapes and
    episode ends as in the module docstring.

    Seeding: every slot is a row of the same jitted program, so there is one
    seed, not one per slot. ``seed(s)`` (what ``PPO(..., seed=s)`` calls)
    makes the next ``reset()`` reseed the swarms' starts with ``s``; without
    one, ``reset()`` continues the environment's generator (first seeded by
    the ``seed`` given here, else by ``FlockVectorEnv``'s own).

    ``get_attr`` returns ``FlockVectorEnv``'s attribute for every slot asked
    for (they share it); ``set_attr`` sets it only when all slots are named;
    ``env_method`` and ``get_images`` raise ``NotImplementedError`` (call the
    method on ``.vec``); ``env_is_wrapped`` is False for every slot (no
    gymnasium wrapper sits below; wrap this VecEnv in ``VecMonitor`` for
    episode statistics).

    Args:
      vec: a :class:`~jaxflock.interop.gymnasium_env.FlockVectorEnv`.
      seed: an int >= 0 for the first ``reset()``, or None.
    """

    def __init__(self, vec: FlockVectorEnv, seed: int | None = None):
        if not isinstance(vec, FlockVectorEnv):
            raise ValueError(f"SB3VecEnv wraps a jaxflock FlockVectorEnv, got {type(vec).__name__}")
        # set before VecEnv.__init__, which reads render_mode through get_attr
        self.vec = vec
        self.approach = vec.approach
        super().__init__(vec.num_envs, vec.single_observation_space, vec.single_action_space)
        self._seed = check_seed(seed)
        self._actions: np.ndarray | None = None

    def seed(self, seed: int | None = None) -> list[int | None]:
        """The seed of the next ``reset()`` (None: continue the generator); the same seed for every slot."""
        self._seed = check_seed(seed)
        return [self._seed] * self.num_envs

    def set_options(self, options: list[dict] | dict | None = None) -> None:
        if options and any(options if isinstance(options, list) else [options]):
            raise NotImplementedError("FlockVectorEnv.reset takes no options")

    def reset(self) -> np.ndarray:
        """Every swarm starts a new episode; returns obs float32 [num_envs, obs]."""
        obs, _ = self.vec.reset(seed=self._seed)
        self._seed = None
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        """One step of every swarm; returns (obs, rewards, dones, infos) as in the module docstring."""
        if self._actions is None:
            raise ValueError("step_wait() needs step_async(actions) first")
        actions, self._actions = self._actions, None
        obs, rewards, terminated, truncated, infos = self.vec.step(actions)
        dones = terminated | truncated
        final_obs, has_final = infos["final_obs"], infos["_final_obs"]
        out: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for k in np.flatnonzero(dones):
            if has_final[k]:
                out[k]["terminal_observation"] = final_obs[k]
            out[k]["TimeLimit.truncated"] = bool(truncated[k] and not terminated[k])
        return obs, rewards.astype(np.float32), dones, out

    def close(self) -> None:
        self.vec.close()

    def _indices(self, indices) -> list[int]:
        picked = list(self._get_indices(indices))
        bad = [
            i
            for i in picked
            if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < self.num_envs
        ]
        if bad:
            raise ValueError(f"env index {bad[0]!r} is not a slot: use 0 .. {self.num_envs - 1}")
        return picked

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        """``FlockVectorEnv``'s ``attr_name``, once per slot asked for (AttributeError if it has none)."""
        value = getattr(self.vec, attr_name)
        return [value] * len(self._indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        """Set ``attr_name`` on the shared ``FlockVectorEnv``: only for all slots at once."""
        if sorted(self._indices(indices)) != list(range(self.num_envs)):
            raise NotImplementedError(
                "the slots share one FlockVectorEnv: set_attr applies to all of them (indices=None), not to some"
            )
        setattr(self.vec, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        raise NotImplementedError(
            f"the slots are rows of one FlockVectorEnv, not separate environments: call "
            f"{method_name!r} on SB3VecEnv.vec once instead of per slot"
        )

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False] * len(self._indices(indices))

    def get_images(self) -> Sequence[np.ndarray | None]:
        raise NotImplementedError("FlockVectorEnv does not render; use FlockParallelEnv(render_mode='rgb_array')")


def vec_env(approach="vector1", seed: int = 0, **kwargs) -> SB3VecEnv:
    """A :class:`FlockVectorEnv` (``approach``, ``seed`` and ``kwargs`` are its
    arguments: ``num_swarms``, ``training_set``, ``n_drones``, ``scenes`` and
    ``path``, ``episode_length``, ...) as an :class:`SB3VecEnv` whose first
    ``reset()`` uses ``seed``."""
    return SB3VecEnv(FlockVectorEnv(approach=approach, seed=seed, **kwargs), seed=seed)


# -------------------------------------------------------- SB3 policy in JAX
_ACTIVATIONS = {
    torch.nn.Tanh: lambda m: ("tanh",),
    torch.nn.ReLU: lambda m: ("relu",),
    torch.nn.SiLU: lambda m: ("silu",),
    torch.nn.Sigmoid: lambda m: ("sigmoid",),
    torch.nn.ELU: lambda m: ("elu", float(m.alpha)),
    torch.nn.LeakyReLU: lambda m: ("leaky_relu", float(m.negative_slope)),
    torch.nn.GELU: lambda m: ("gelu", m.approximate == "tanh"),
}


def _activate(spec: tuple, x: jax.Array) -> jax.Array:
    name, *arg = spec
    if name == "tanh":
        return jnp.tanh(x)
    if name == "relu":
        return jax.nn.relu(x)
    if name == "silu":
        return jax.nn.silu(x)
    if name == "sigmoid":
        return jax.nn.sigmoid(x)
    if name == "elu":
        return jax.nn.elu(x, arg[0])
    if name == "leaky_relu":
        return jax.nn.leaky_relu(x, arg[0])
    return jax.nn.gelu(x, approximate=arg[0])


@struct.dataclass
class SB3Policy:
    """An SB3 actor in JAX (build it with :func:`from_sb3`).

    Attributes:
      layers: ((W [in, out], b [out]), ...): the actor MLP's hidden layers, then the action-mean layer.
      activations: one static spec per hidden layer, e.g. ``("tanh",)`` or ``("elu", alpha)``.
      obs_shift_hi, obs_shift_lo: [obs] VecNormalize's mean as a float32 pair
        (``hi + lo``), or None without normalisation.
      obs_scale: [obs] ``sqrt(var + epsilon)``, or None.
      clip_obs: normalised observations are clipped to [-clip_obs, clip_obs].
      approach: the :class:`~jaxflock.task.approaches.Approach` (static).
    """

    layers: tuple
    obs_shift_hi: jax.Array | None
    obs_shift_lo: jax.Array | None
    obs_scale: jax.Array | None
    activations: tuple = struct.field(pytree_node=False)
    clip_obs: float = struct.field(pytree_node=False)
    approach: approaches.Approach = struct.field(pytree_node=False)

    def normalise(self, obs: jax.Array) -> jax.Array:
        """``obs`` [..., obs] as VecNormalize hands it to the network ([..., obs])."""
        if self.obs_scale is None:
            return obs
        # SB3 subtracts a float64 mean; hi then lo keeps that difference close to float64's
        # where a feature barely varies and the scale divides by a tiny standard deviation
        centred = (obs - self.obs_shift_hi) - self.obs_shift_lo
        return jnp.clip(centred / self.obs_scale, -self.clip_obs, self.clip_obs)

    def mean(self, obs: jax.Array) -> jax.Array:
        """The Gaussian's mean, unclipped: [..., obs] -> [..., A]."""
        x = self.normalise(obs)
        for (w, b), spec in zip(self.layers[:-1], self.activations):
            x = _activate(spec, x @ w + b)
        w, b = self.layers[-1]
        return x @ w + b

    def act(self, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        """SB3's deterministic action: the mean clipped to the approach's box ([..., obs] -> [..., A])."""
        return jnp.clip(self.mean(obs), self.approach.action_low, self.approach.action_high)


def _actor_policy(model) -> ActorCriticPolicy:
    policy = model.policy if isinstance(model, BaseAlgorithm) else model
    if type(policy) is not ActorCriticPolicy:
        name = type(model).__name__ if policy is model else f"{type(model).__name__} (policy {type(policy).__name__})"
        raise ValueError(f"from_sb3 needs an SB3 PPO or A2C model with MlpPolicy (an ActorCriticPolicy), got {name}")
    if not isinstance(policy.action_dist, DiagGaussianDistribution):
        raise ValueError(
            f"from_sb3 needs a Gaussian policy over a Box action space (use_sde=False), got {type(policy.action_dist).__name__}"
        )
    extractor = policy.pi_features_extractor
    if type(extractor) is not FlattenExtractor:
        raise ValueError(f"from_sb3 needs the FlattenExtractor features extractor, got {type(extractor).__name__}")
    return policy


def _mlp_layers(policy: ActorCriticPolicy) -> tuple[list, list]:
    """The actor's (Linear modules, activation specs): Linear, activation, ..., action_net."""
    linears, acts = [], []
    modules = list(policy.mlp_extractor.policy_net)
    for k, m in enumerate(modules):
        if k % 2 == 0:
            if not isinstance(m, torch.nn.Linear):
                raise ValueError(f"from_sb3 supports Linear/activation MLPs; layer {k} of the policy net is {m!r}")
            linears.append(m)
        else:
            make = _ACTIVATIONS.get(type(m))
            if make is None:
                names = ", ".join(sorted(t.__name__ for t in _ACTIVATIONS))
                raise ValueError(f"unsupported activation {type(m).__name__} in the policy net: use one of {names}")
            acts.append(make(m))
    if len(linears) != len(acts):
        raise ValueError(f"from_sb3 supports Linear/activation MLPs; the policy net ends with {modules[-1]!r}")
    if not isinstance(policy.action_net, torch.nn.Linear):
        raise ValueError(f"from_sb3 needs a Linear action net, got {policy.action_net!r}")
    return linears + [policy.action_net], acts


def _approach_of(model, approach) -> approaches.Approach:
    if approach is not None:
        return approaches.get(approach)
    env = model.get_env() if isinstance(model, BaseAlgorithm) else None
    base = env.unwrapped if env is not None else None
    if isinstance(base, SB3VecEnv):
        return base.approach
    raise ValueError("give approach=: the model's environment is not a jaxflock SB3VecEnv (or the model has none)")


def _check_spaces(policy: ActorCriticPolicy, spec: approaches.Approach) -> int:
    obs_shape, act_space = policy.observation_space.shape, policy.action_space
    if obs_shape != (spec.obs_size,):
        raise ValueError(
            f"the model's observations have shape {obs_shape}, approach {spec.name!r} gives ({spec.obs_size},)"
        )
    if act_space.shape != (spec.action_size,):
        raise ValueError(
            f"the model's actions have shape {act_space.shape}, approach {spec.name!r} takes ({spec.action_size},)"
        )
    box = (np.float32(spec.action_low), np.float32(spec.action_high))
    if not (np.all(act_space.low == box[0]) and np.all(act_space.high == box[1])):
        raise ValueError(
            f"the model's action box [{act_space.low.min():g}, {act_space.high.max():g}] is not approach "
            f"{spec.name!r}'s [{spec.action_low:g}, {spec.action_high:g}]"
        )
    return spec.obs_size


def _normaliser(vecnormalize, obs_size: int):
    """(hi, lo, scale, clip) of VecNormalize's observation statistics, or Nones."""
    if vecnormalize is not None and not isinstance(vecnormalize, VecNormalize):
        raise ValueError(f"vecnormalize must be an SB3 VecNormalize (or None), got {type(vecnormalize).__name__}")
    if vecnormalize is None or not vecnormalize.norm_obs:
        return None, None, None, float("inf")
    rms = vecnormalize.obs_rms
    if isinstance(rms, dict):
        raise ValueError("vecnormalize normalises a Dict observation space; from_sb3 needs one Box")
    mean, var = np.asarray(rms.mean, np.float64), np.asarray(rms.var, np.float64)
    if mean.shape != (obs_size,):
        raise ValueError(
            f"vecnormalize's observation statistics have shape {mean.shape}, the model's observations ({obs_size},)"
        )
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and np.all(var >= 0)):
        raise ValueError("vecnormalize's observation mean/var must be finite, the var >= 0")
    hi = mean.astype(np.float32)
    lo = (mean - hi.astype(np.float64)).astype(np.float32)
    scale = np.sqrt(var + float(vecnormalize.epsilon)).astype(np.float32)
    return jnp.asarray(hi), jnp.asarray(lo), jnp.asarray(scale), float(vecnormalize.clip_obs)


def from_sb3(model, vecnormalize=None, approach=None) -> SB3Policy:
    """A trained SB3 policy as a jaxflock policy (:class:`SB3Policy`).

    Args:
      model: an SB3 ``PPO`` or ``A2C`` with ``MlpPolicy`` over Box spaces
        (or its ``ActorCriticPolicy``): a Flatten features extractor, an actor
        MLP of Linear layers with Tanh, ReLU, SiLU, Sigmoid, ELU, LeakyReLU or
        GELU between them, a Gaussian head without gSDE.
      vecnormalize: the ``VecNormalize`` the model was trained under (its
        observation mean, var, ``epsilon`` and ``clip_obs`` are applied before
        the network; reward statistics do not matter to acting), or None.
      approach: the approach the model acts for (value or registered name);
        default: the model's environment's, when that is an :class:`SB3VecEnv`.

    Raises ValueError (one line, naming the value) for another model type or
    architecture, sizes that do not match the approach, or a ``vecnormalize``
    whose statistics do not fit the observations. A model trained under a
    ``VecNormalize`` that is not passed is refused too: its network never saw
    raw observations.
    """
    policy = _actor_policy(model)
    spec = _approach_of(model, approach)
    obs_size = _check_spaces(policy, spec)
    if vecnormalize is None and isinstance(model, BaseAlgorithm):
        env = model.get_env()
        while isinstance(env, VecEnvWrapper):
            if isinstance(env, VecNormalize) and env.norm_obs:
                raise ValueError(
                    "the model was trained under VecNormalize: pass it as vecnormalize= (its statistics are part of the policy)"
                )
            env = env.venv
    linears, acts = _mlp_layers(policy)

    def as_jax(t):
        return jnp.asarray(t.detach().cpu().numpy().astype(np.float32))

    layers = tuple(
        (as_jax(m.weight).T, as_jax(m.bias) if m.bias is not None else jnp.zeros(m.out_features, jnp.float32))
        for m in linears
    )
    if layers[0][0].shape[0] != obs_size:
        raise ValueError(f"the policy net takes {layers[0][0].shape[0]} inputs, the observations have {obs_size}")
    hi, lo, scale, clip = _normaliser(vecnormalize, obs_size)
    return SB3Policy(
        layers=layers,
        obs_shift_hi=hi,
        obs_shift_lo=lo,
        obs_scale=scale,
        activations=tuple(acts),
        clip_obs=clip,
        approach=spec,
    )


def max_abs_difference(model, policy: SB3Policy, obs, vecnormalize=None) -> float:
    """The largest difference of ``policy.mean(obs)`` from torch's own
    deterministic action of ``model`` before clipping (SB3's
    ``get_distribution(...).get_actions(deterministic=True)``), on raw
    observations ``obs`` [B, obs] normalised by ``vecnormalize.normalize_obs``
    (SB3's code) when given: the check that a conversion is exact (float32
    rounding: about 1e-6)."""
    actor = _actor_policy(model)
    obs = np.asarray(obs, np.float32)
    seen = obs if vecnormalize is None else np.asarray(vecnormalize.normalize_obs(obs), np.float32)
    with torch.no_grad():
        x = torch.as_tensor(seen, device=actor.device)
        theirs = actor.get_distribution(x).get_actions(deterministic=True).cpu().numpy()
    mine = np.asarray(policy.mean(jnp.asarray(obs)))
    return float(np.max(np.abs(mine - theirs)))
