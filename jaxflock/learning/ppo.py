"""PPO for per-drone shared policies, built the brax way.

One training iteration is one jitted function: ``batch_size * num_minibatches
// num_envs`` unrolls of ``unroll_length`` steps (``lax.scan`` over the
vmapped environments), then ``num_updates_per_batch`` epochs of SGD over
``num_minibatches`` minibatches. Hyperparameters carry the names of
``brax.training.agents.ppo.train``. What brax has is reused: its networks
(:func:`brax.training.agents.ppo.networks.make_ppo_networks`), running
statistics for observation normalisation, and GAE
(:func:`brax.training.agents.ppo.losses.compute_gae`). What brax lacks is
written here: the per-drone batch and the masks.

The batch: every environment trajectory of an unroll has N rows, one per
drone, and all rows share one policy (parameter sharing). A row's
transition counts only while it is valid (a member alive before the step);
the leader's rows and removed drones' rows are masked out of the policy,
value and entropy losses, out of the advantage normalisation, and out of the
observation statistics. A drone's removal terminates its own trajectory, so
no value flows back across it.

Devices: environments are sharded over all local devices with
``jax.sharding`` (``num_envs`` must divide by the device count); the program
is the one-device program, partitioned by XLA, so results match one device
to float rounding.

``num_timesteps`` counts member drone-steps (environment steps times N - 1).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.training.acme import running_statistics, specs
from brax.training.agents.ppo import losses as brax_losses
from brax.training.agents.ppo import networks as ppo_networks
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from .. import approaches
from ..dynamics import EnvParams
from ..scene import MAX_TRAINING_SEED
from . import rl_env
from .training_sets import TRAINING_SETS, build_slot_params, plan_slots

TRAINER_APPROACHES = ("weights", "vector1", "vector2", "yawpitch")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Everything a training run depends on (frozen; saved with checkpoints).

    PPO hyperparameters are named as in ``brax.training.agents.ppo.train``.
    """

    approach: str = "vector2"
    training_set: str = "small"
    num_timesteps: int = 2_000_000
    num_envs: int = 32
    unroll_length: int = 20
    batch_size: int = 32
    num_minibatches: int = 4
    num_updates_per_batch: int = 2
    learning_rate: float = 1e-3
    entropy_cost: float = 1e-3
    discounting: float = 0.97
    gae_lambda: float = 0.95
    clipping_epsilon: float = 0.2
    vf_loss_coefficient: float = 0.5
    max_grad_norm: float | None = 1.0
    normalize_observations: bool = True
    normalize_advantage: bool = True
    reward_scaling: float = 0.01
    episode_length: int = 1000
    policy_hidden_layer_sizes: tuple[int, ...] = (64, 64)
    value_hidden_layer_sizes: tuple[int, ...] = (64, 64)
    random_starts: bool = True
    random_fields: bool = False
    n_drones: int = 30
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "policy_hidden_layer_sizes", tuple(int(v) for v in self.policy_hidden_layer_sizes))
        object.__setattr__(self, "value_hidden_layer_sizes", tuple(int(v) for v in self.value_hidden_layer_sizes))
        if self.approach not in TRAINER_APPROACHES + ("central",):
            raise ValueError(f"unknown approach {self.approach!r} to train: use one of "
                             f"{', '.join(TRAINER_APPROACHES + ('central',))}")
        if self.training_set not in TRAINING_SETS:
            raise ValueError(f"unknown training set {self.training_set!r}: use one of {', '.join(TRAINING_SETS)}")
        for name in ("num_envs", "unroll_length", "batch_size", "num_minibatches", "num_updates_per_batch",
                     "num_timesteps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if (self.batch_size * self.num_minibatches) % self.num_envs:
            raise ValueError(f"batch_size * num_minibatches ({self.batch_size} * {self.num_minibatches} = "
                             f"{self.batch_size * self.num_minibatches}) must be divisible by num_envs "
                             f"({self.num_envs})")
        for name in ("learning_rate", "discounting", "gae_lambda", "clipping_epsilon", "reward_scaling"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if self.n_drones < 2:
            raise ValueError(f"n_drones must be >= 2, got {self.n_drones}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= MAX_TRAINING_SEED:
            # suites draw their scenes from PRNGKey(10000 + k) and up: training keys stay clear of them
            raise ValueError(f"seed must be an integer in 0..{MAX_TRAINING_SEED} (larger keys belong to the "
                             f"evaluation suites), got {self.seed!r}")

    @property
    def unrolls_per_iteration(self) -> int:
        return self.batch_size * self.num_minibatches // self.num_envs

    @property
    def drone_steps_per_iteration(self) -> int:
        return self.unrolls_per_iteration * self.unroll_length * self.num_envs * (self.n_drones - 1)

    @property
    def num_iterations(self) -> int:
        return max(1, -(-self.num_timesteps // self.drone_steps_per_iteration))

    def rl_config(self) -> rl_env.RLConfig:
        return rl_env.RLConfig(approach=self.approach, random_starts=self.random_starts,
                               episode_length=self.episode_length, reward_scaling=self.reward_scaling)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "PPOConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}")
        return cls(**data)


@functools.lru_cache(maxsize=None)
def make_networks(approach: str, policy_hidden: tuple[int, ...], value_hidden: tuple[int, ...]):
    """brax PPO networks for an approach's observation and action sizes."""
    spec = approaches.get(approach)
    return ppo_networks.make_ppo_networks(
        spec.obs_size, spec.action_size,
        preprocess_observations_fn=running_statistics.normalize,
        policy_hidden_layer_sizes=policy_hidden,
        value_hidden_layer_sizes=value_hidden,
    )


def to_action_box(approach: str, u: jax.Array) -> jax.Array:
    """Map tanh outputs in [-1, 1] to the approach's action box."""
    spec = approaches.get(approach)
    lo, hi = spec.action_low, spec.action_high
    return lo + (u + 1.0) * 0.5 * (hi - lo)


@struct.dataclass
class NetworkParams:
    policy: Any
    value: Any


@struct.dataclass
class TrainState:
    """Everything that evolves during training (checkpointed whole)."""

    params: NetworkParams
    normalizer: running_statistics.RunningStatisticsState
    opt_state: Any
    env_state: rl_env.RLState
    key: jax.Array
    env_steps: jax.Array
    iteration: jax.Array


@struct.dataclass
class Batch:
    """Rollout data, [U * E, T, N, ...] (trajectories, time, drones)."""

    obs: jax.Array
    raw_action: jax.Array
    log_prob: jax.Array
    reward: jax.Array
    valid: jax.Array
    termination: jax.Array
    truncation: jax.Array
    next_obs: jax.Array  # [U * E, N, obs]: the observation after the last step


def _expand(mask: jax.Array, like: jax.Array) -> jax.Array:
    """[E] mask broadcast against an [E, ...] array."""
    return mask.reshape(mask.shape + (1,) * (like.ndim - mask.ndim))


def _optimizer(cfg: PPOConfig):
    chain = [optax.clip_by_global_norm(cfg.max_grad_norm)] if cfg.max_grad_norm else []
    return optax.chain(*chain, optax.adam(cfg.learning_rate))


class Trainer:
    """Builds the environments, the networks and the jitted iteration.

    Args:
      cfg: the run's configuration.
      env_params: optional stacked [E, ...] environment parameters (default:
        built from ``cfg.training_set``).
      devices: devices to shard environments over (default: all local).
    """

    def __init__(self, cfg: PPOConfig, env_params: EnvParams | None = None, devices=None):
        if cfg.approach not in TRAINER_APPROACHES:
            raise ValueError(f"approach {cfg.approach!r} trains through brax.training.agents.ppo.train "
                             "(jaxflock.learning.run.train_central), not this trainer")
        self.cfg = cfg
        self.rl_cfg = cfg.rl_config()
        self.spec = approaches.get(cfg.approach)
        self.devices = list(devices) if devices is not None else jax.local_devices()
        if cfg.num_envs % len(self.devices):
            raise ValueError(f"num_envs ({cfg.num_envs}) must be divisible by the {len(self.devices)} devices")
        if env_params is None:
            plan = plan_slots(cfg.training_set, cfg.num_envs, cfg.seed, cfg.random_fields)
            env_params = build_slot_params(plan, cfg.n_drones)
            self.plan = plan
        if env_params.starts.shape[0] != cfg.num_envs:
            raise ValueError(f"env_params hold {env_params.starts.shape[0]} environments, cfg.num_envs is {cfg.num_envs}")
        self.mesh = Mesh(np.asarray(self.devices), ("env",))
        self.env_sharding = NamedSharding(self.mesh, PartitionSpec("env"))
        self.replicated = NamedSharding(self.mesh, PartitionSpec())
        self.env_params = jax.device_put(env_params, self.env_sharding)
        self.networks = make_networks(cfg.approach, cfg.policy_hidden_layer_sizes, cfg.value_hidden_layer_sizes)
        self.optimizer = _optimizer(cfg)
        self._iteration = jax.jit(self._iteration_fn, donate_argnums=(0,))

    # ------------------------------------------------------------------ init
    def init(self, key: jax.Array | None = None) -> TrainState:
        cfg = self.cfg
        key = jax.random.PRNGKey(cfg.seed) if key is None else key
        k_policy, k_value, k_env, key = jax.random.split(key, 4)
        params = NetworkParams(self.networks.policy_network.init(k_policy),
                               self.networks.value_network.init(k_value))
        obs_dtype = jnp.zeros(()).dtype if jax.config.jax_enable_x64 else jnp.float32
        normalizer = running_statistics.init_state(specs.Array((self.spec.obs_size,), obs_dtype))
        k_env, k_clock = jax.random.split(k_env)
        env_keys = jax.random.split(k_env, cfg.num_envs)
        env_state = jax.jit(jax.vmap(functools.partial(rl_env.reset, cfg=self.rl_cfg)),
                            out_shardings=self.env_sharding)(self.env_params, env_keys)
        env_state, normalizer = self._warm_up(env_state, normalizer, k_clock)
        state = TrainState(params=params, normalizer=normalizer, opt_state=self.optimizer.init(params),
                           env_state=env_state, key=key, env_steps=jnp.zeros((), jnp.int32),
                           iteration=jnp.zeros((), jnp.int32))
        return self.place(state)

    def _warm_up(self, env_state, normalizer, key):
        """Give every environment its own episode age, and the normaliser a start.

        Started together, all episodes would end together (truncation depends
        on how long a swarm has flown), and batch statistics would swing with
        the episode phase. A warm-up of ``episode_length`` steps with random
        actions restarts environment e at its own random step s_e, so the
        ages spread over [0, episode_length). Its valid observations seed the
        normaliser, so the first update does not switch every environment's
        behaviour at once (which would synchronise them again). Not counted
        as training.
        """
        length = self.cfg.episode_length or 500
        k_when, k_act = jax.random.split(key)
        restart_at = jax.random.randint(k_when, (self.cfg.num_envs,), 0, length)
        step = jax.vmap(functools.partial(rl_env.step, cfg=self.rl_cfg))
        lo, hi = self.spec.action_low, self.spec.action_high
        normalize = self.cfg.normalize_observations

        def body(carry, inputs):
            state, norm = carry
            t, k = inputs
            if normalize:
                norm = running_statistics.update(norm, state.obs, weights=jax.vmap(rl_env.members)(state.swarm).astype(
                    state.obs.dtype) if self.spec.per_drone else None)
            action = jax.random.uniform(k, state.obs.shape[:-1] + (self.spec.action_size,), state.obs.dtype, lo, hi)
            state = step(self.env_params, state, action)
            restart = restart_at == t
            swarm = jax.tree_util.tree_map(lambda a, b: jnp.where(_expand(restart, a), a, b), state.start, state.swarm)
            state = state.replace(swarm=swarm, obs=jnp.where(_expand(restart, state.obs), state.start_obs, state.obs),
                                  steps=jnp.where(restart, 0, state.steps))
            return (state, norm), None

        def run(state, norm):
            (state, norm), _ = jax.lax.scan(body, (state, norm), (jnp.arange(length), jax.random.split(k_act, length)))
            return state, norm

        return jax.jit(run, out_shardings=(self.env_sharding, self.replicated))(env_state, normalizer)

    def place(self, state: TrainState) -> TrainState:
        """Shard the environment state over the devices, replicate the rest."""
        shard = lambda tree, sh: jax.tree_util.tree_map(lambda x: jax.device_put(x, sh), tree)  # noqa: E731
        return state.replace(
            params=shard(state.params, self.replicated), normalizer=shard(state.normalizer, self.replicated),
            opt_state=shard(state.opt_state, self.replicated), env_state=shard(state.env_state, self.env_sharding),
            key=shard(state.key, self.replicated), env_steps=shard(state.env_steps, self.replicated),
            iteration=shard(state.iteration, self.replicated))

    # --------------------------------------------------------------- rollout
    def _policy_sample(self, params, normalizer, obs, key):
        dist = self.networks.parametric_action_distribution
        logits = self.networks.policy_network.apply(normalizer, params.policy, obs)
        raw = dist.sample_no_postprocessing(logits, key)
        return raw, dist.log_prob(logits, raw), to_action_box(self.cfg.approach, dist.postprocess(raw))

    def _unroll(self, params, normalizer, env_state, key):
        """``unroll_length`` steps of every environment: data [T, E, N, ...]."""
        step = jax.vmap(functools.partial(rl_env.step, cfg=self.rl_cfg))

        def body(carry, _):
            state, key = carry
            key, k_act = jax.random.split(key)
            raw, log_prob, action = self._policy_sample(params, normalizer, state.obs, k_act)
            new = step(self.env_params, state, action)
            # a drone's trajectory ends at its removal, at termination, and where it is not valid
            term = (new.member_done | ~new.valid).astype(raw.dtype)
            trunc = (new.truncated[:, None] & ~new.member_done).astype(raw.dtype)
            data = (state.obs, raw, log_prob, new.reward, new.valid, term, trunc, new.done)
            return (new, key), data

        (env_state, _), data = jax.lax.scan(body, (env_state, key), None, length=self.cfg.unroll_length)
        return env_state, data

    # ------------------------------------------------------------------ loss
    def _loss(self, params, normalizer, mb: Batch, key):
        cfg = self.cfg
        dist = self.networks.parametric_action_distribution
        logits = self.networks.policy_network.apply(normalizer, params.policy, mb.obs)
        values = self.networks.value_network.apply(normalizer, params.value, mb.obs)  # [B, T, N]
        bootstrap = self.networks.value_network.apply(normalizer, params.value, mb.next_obs)  # [B, N]
        b, t, n = values.shape
        to_tb = lambda x: jnp.swapaxes(x, 0, 1).reshape(t, b * n)  # noqa: E731  [B,T,N] -> [T, B*N]
        vs, adv = brax_losses.compute_gae(
            truncation=to_tb(mb.truncation), termination=to_tb(mb.termination), rewards=to_tb(mb.reward),
            values=to_tb(values), bootstrap_value=bootstrap.reshape(b * n), lambda_=cfg.gae_lambda,
            discount=cfg.discounting)
        mask = to_tb(mb.valid & (mb.truncation == 0))
        count = jnp.maximum(jnp.sum(mask), 1).astype(values.dtype)
        # where, not a product: a masked row must not bring an inf or NaN into the sums
        mean = lambda x: jnp.sum(jnp.where(mask, x, 0.0)) / count  # noqa: E731
        if cfg.normalize_advantage:
            mu = mean(adv)
            adv = (adv - mu) * jax.lax.rsqrt(mean((adv - mu) ** 2) + 1e-8)
        log_prob = to_tb(dist.log_prob(logits, mb.raw_action))
        ratio = jnp.exp(log_prob - to_tb(mb.log_prob))
        surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clipping_epsilon, 1 + cfg.clipping_epsilon) * adv)
        policy_loss = -mean(surrogate)
        value_loss = cfg.vf_loss_coefficient * 0.5 * mean((vs - to_tb(values)) ** 2)
        entropy = mean(to_tb(dist.entropy(logits, key)))
        total = policy_loss + value_loss - cfg.entropy_cost * entropy
        return total, {"policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
                       "valid_samples": count}

    def _sgd(self, params, opt_state, normalizer, batch: Batch, key):
        cfg = self.cfg
        grad_fn = jax.grad(self._loss, has_aux=True)

        def minibatch_step(carry, mb):
            params, opt_state, key = carry
            key, k_loss = jax.random.split(key)
            grads, aux = grad_fn(params, normalizer, mb, k_loss)
            updates, opt_state = self.optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state, key), aux

        def epoch(carry, _):
            params, opt_state, key = carry
            key, k_perm = jax.random.split(key)
            total = batch.reward.shape[0]
            perm = jax.random.permutation(k_perm, total)
            shuffled = jax.tree_util.tree_map(
                lambda x: x[perm].reshape((cfg.num_minibatches, cfg.batch_size) + x.shape[1:]), batch)
            (params, opt_state, key), aux = jax.lax.scan(minibatch_step, (params, opt_state, key), shuffled)
            return (params, opt_state, key), aux

        (params, opt_state, _), aux = jax.lax.scan(epoch, (params, opt_state, key), None,
                                                   length=cfg.num_updates_per_batch)
        return params, opt_state, jax.tree_util.tree_map(jnp.mean, aux)

    # ------------------------------------------------------------- iteration
    def _iteration_fn(self, state: TrainState):
        cfg = self.cfg
        key, k_unroll, k_sgd = jax.random.split(state.key, 3)
        env_state = jax.vmap(functools.partial(rl_env.refresh_start, cfg=self.rl_cfg))(self.env_params,
                                                                                        state.env_state)

        def collect(carry, k):
            env_state = carry
            env_state, data = self._unroll(state.params, state.normalizer, env_state, k)
            return env_state, (data, env_state.obs)

        env_state, (data, last_obs) = jax.lax.scan(
            collect, env_state, jax.random.split(k_unroll, cfg.unrolls_per_iteration))
        obs, raw, log_prob, reward, valid, term, trunc, done = data  # each [U, T, E, N, ...]

        def trajectories(x):  # [U, T, E, ...] -> [U * E, T, ...]
            x = jnp.swapaxes(x, 1, 2)
            return x.reshape((-1,) + x.shape[2:])

        batch = Batch(obs=trajectories(obs), raw_action=trajectories(raw), log_prob=trajectories(log_prob),
                      reward=trajectories(reward), valid=trajectories(valid), termination=trajectories(term),
                      truncation=trajectories(trunc), next_obs=last_obs.reshape((-1,) + last_obs.shape[2:]))
        normalizer = state.normalizer
        if cfg.normalize_observations:
            # statistics of valid member observations only
            normalizer = running_statistics.update(normalizer, batch.obs, weights=batch.valid.astype(obs.dtype))
        params, opt_state, losses = self._sgd(state.params, state.opt_state, normalizer, batch, k_sgd)
        n_valid = jnp.maximum(jnp.sum(batch.valid), 1)
        metrics = dict(losses)
        metrics.update({
            "mean_reward": jnp.sum(batch.reward) / n_valid / cfg.reward_scaling,
            "alive_fraction": jnp.mean(valid[..., 1:]),
            "episodes": jnp.sum(done),
            "removals": jnp.sum(term * valid),
        })
        new = TrainState(params=params, normalizer=normalizer, opt_state=opt_state, env_state=env_state, key=key,
                         env_steps=state.env_steps + cfg.drone_steps_per_iteration,
                         iteration=state.iteration + 1)
        return new, metrics

    def iteration(self, state: TrainState) -> tuple[TrainState, dict]:
        """One jitted training iteration (the input state is donated)."""
        return self._iteration(state)

    def compile(self, state: TrainState):
        """Compile the iteration ahead of time (so timing excludes it)."""
        return self._iteration.lower(state).compile()

    # ----------------------------------------------------------------- train
    def train(self, state: TrainState | None = None, progress: Callable[[dict], None] | None = None,
              on_iteration: Callable[[TrainState, dict], None] | None = None) -> TrainState:
        """Iterate until ``num_timesteps`` drone-steps (or resume from ``state``).

        ``progress`` gets a dict per iteration: iteration, drone_steps,
        drone_steps_per_s, seconds_left and the iteration's metrics.
        """
        state = self.init() if state is None else self.place(state)
        start_it = int(state.iteration)
        total = self.cfg.num_iterations
        run = self.compile(state)  # ahead of the loop, so rates exclude compile time
        t_start, done_its = time.perf_counter(), 0
        for _ in range(start_it, total):
            t0 = time.perf_counter()
            state, metrics = run(state)
            nl = state.env_state.swarm.neighbours
            if nl is not None and bool(np.any(np.asarray(nl.overflow))):
                from ..env import NeighbourOverflowError

                raise NeighbourOverflowError(
                    f"a training swarm outgrew its neighbour list (a drone had {int(np.max(np.asarray(nl.max_count)))} "
                    f"neighbours, capacity {self.env_params.list_spec.capacity}); use fewer drones or build the "
                    "environment parameters with a larger list_spec")
            metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
            dt = time.perf_counter() - t0
            done_its += 1
            rate = self.cfg.drone_steps_per_iteration / dt
            elapsed = time.perf_counter() - t_start
            row = {"iteration": int(state.iteration), "drone_steps": int(state.env_steps),
                   "seconds": elapsed, "drone_steps_per_s": rate,
                   "seconds_left": elapsed / done_its * (total - int(state.iteration)), **metrics}
            if progress is not None:
                progress(row)
            if on_iteration is not None:
                on_iteration(state, row)
        return state


def policy_from_state(cfg: PPOConfig, state: TrainState, deterministic: bool = True):
    """The trained policy (a :class:`~jaxflock.learning.policy.NetworkPolicy`)."""
    from .policy import NetworkPolicy

    return NetworkPolicy(normalizer=jax.device_get(state.normalizer), policy_params=jax.device_get(state.params.policy),
                         approach=cfg.approach, policy_hidden=cfg.policy_hidden_layer_sizes,
                         value_hidden=cfg.value_hidden_layer_sizes, deterministic=deterministic)
