"""PPO for per-drone shared policies, as one pure function of a key.

``make_train(cfg)`` returns a :class:`Trainer` whose ``train(key,
env_params) -> (train_state, metrics)`` is the whole run (initialisation, a
warm-up, then ``cfg.num_iterations`` iterations under ``lax.scan``) as a pure
function, jittable whole and vmappable over keys (many seeds in one program),
in the shape of purejaxrl's ``make_train`` with brax's names. The approach,
reward, truncation and network factory are values of the config (or given to
``make_train`` as keywords). One iteration is
``batch_size * num_minibatches // num_envs`` unrolls of ``unroll_length``
steps (``lax.scan`` over the vmapped environments), then
``num_updates_per_batch`` epochs of SGD over ``num_minibatches``
minibatches. The pieces are exposed for the host loop: ``Trainer.init(key,
env_params)`` and ``Trainer.iterations(state, env_params, n)`` (n iterations
under one scan). :func:`jaxflock.learning.loop.fit` runs them K iterations
per host call, checks the sticky neighbour-list overflow flag once per K and
hands every K iterations to a callback (logging, checkpoints).

What brax has is reused: its networks and running statistics
(:mod:`jaxflock.learning.networks`). The masked GAE and loss are
:mod:`jaxflock.learning.losses`.

The batch: every environment trajectory of an unroll has N rows, one per
drone, and all rows share one policy (parameter sharing). A row's
transition counts only while it is valid (a member alive before the step);
the leader's rows and removed drones' rows are masked out of the policy,
value and entropy losses, out of the advantage normalisation, and out of the
observation statistics. A drone's removal terminates its own trajectory, so
no value flows back across it.

Devices: the host loop (:mod:`jaxflock.learning.loop`) shards environments
over all devices with ``jax.sharding`` (``num_envs`` must divide by the device
count), the devices of every process in a multi-process run
(:mod:`jaxflock.learning.distributed`); the program is the one-device
program, partitioned by XLA, so results match one device to float rounding.

``num_timesteps`` counts member drone-steps (environment steps times N - 1).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from brax.training import distribution
from brax.training.acme import running_statistics, specs

from ..native import kernels
from ..sim import neighbours
from ..sim.dynamics import EnvParams
from ..sim.params import float_dtype
from . import training_env
from .config import PPOConfig
from .losses import entropy_given_noise, masked_gae, ppo_loss  # noqa: F401 (re-exported)
from .network_policy import NetworkPolicy
from .networks import NetworkParams, kernel_fits, make_networks, to_action_box
from .state import Batch, TrainState, _expand, drone_columns, time_major  # noqa: F401 (re-exported)
from .training_sets import build_env_params, build_seed_params  # noqa: F401 (re-exported)


def _optimizer(cfg: PPOConfig):
    chain = [optax.clip_by_global_norm(cfg.max_grad_norm)] if cfg.max_grad_norm else []
    return optax.chain(*chain, optax.adam(cfg.learning_rate))


def check_trainable(cfg: PPOConfig) -> None:
    if cfg.trainer != "jaxflock":
        raise ValueError(
            f"approach {cfg.approach.name!r} has one action per swarm: it trains through "
            "brax.training.agents.ppo.train (jaxflock.learning.run.train_central), not this trainer"
        )


class Trainer(NamedTuple):
    """A training run of ``cfg`` as pure functions (see :func:`make_train`)."""

    init: Callable  # (key, env_params) -> TrainState
    iteration: Callable  # (state, env_params) -> (state, metrics)
    iterations: Callable  # (state, env_params, n) -> (state, metrics [n]); n static
    train: Callable  # (key, env_params) -> (state, metrics [num_iterations])
    networks: Any  # brax PPONetworks
    cfg: PPOConfig
    loss: Callable  # (params, normalizer, batch, key, noise=None) -> (loss, aux)
    unroll: Callable  # (params, normalizer, env_params, env_state, key) -> (env_state, normalizer, data)
    rollout_advantages: Callable  # (params, normalizer, batch) -> batch with GAE's advantages and targets


def make_train(cfg: PPOConfig, **values) -> Trainer:
    """The training run of ``cfg`` as pure functions of a key and the environments.

    Args:
      cfg: the run's configuration.
      **values: ``approach=``, ``reward=``, ``truncation=``, ``network_factory=``
        (or any other field): ``cfg`` with these replaced.

    Returns a :class:`Trainer`: ``train(key, env_params) -> (state, metrics)``
    (metrics: a dict of [num_iterations] arrays), ``init(key, env_params) ->
    TrainState``, ``iteration(state, env_params) -> (state, metrics)`` and
    ``iterations(state, env_params, n) -> (state, metrics)`` (``n`` static),
    ``networks`` and ``cfg``. Nothing is closed over but ``cfg``: parameters
    enter as arguments, so ``jax.vmap`` over keys and parameters trains seeds
    side by side.
    """
    cfg = dataclasses.replace(cfg, **values) if values else cfg
    check_trainable(cfg)
    spec = cfg.approach
    nets = make_networks(spec, cfg.networks)
    use_kernel = cfg.sgd_kernel and kernel_fits(cfg.networks)
    dist = nets.parametric_action_distribution
    optimizer = _optimizer(cfg)
    env_step = jax.vmap(functools.partial(training_env.step, cfg=cfg.task))

    # ---------------------------------------------------------------- init
    def warm_up(env_params, env_state, normalizer, key):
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
        length = cfg.episode_length or 500
        k_when, k_act = jax.random.split(key)
        restart_at = jax.random.randint(k_when, (cfg.num_envs,), 0, length)
        lo, hi = spec.action_low, spec.action_high

        def body(carry, inputs):
            state, norm = carry
            t, k = inputs
            if cfg.normalize_observations:
                weights = (
                    neighbours.alive_members(state.swarm.alive).astype(state.obs.dtype) if spec.per_drone else None
                )
                norm = running_statistics.update(norm, state.obs, weights=weights)
            action = jax.random.uniform(k, state.obs.shape[:-1] + (spec.action_size,), state.obs.dtype, lo, hi)
            state = env_step(env_params, state, action)
            restart = restart_at == t
            swarm = jax.tree_util.tree_map(lambda a, b: jnp.where(_expand(restart, a), a, b), state.start, state.swarm)
            state = state.replace(
                swarm=swarm,
                obs=jnp.where(_expand(restart, state.obs), state.start_obs, state.obs),
                steps=jnp.where(restart, 0, state.steps),
            )
            return (state, norm), None

        (env_state, normalizer), _ = jax.lax.scan(
            body, (env_state, normalizer), (jnp.arange(length), jax.random.split(k_act, length))
        )
        return env_state, normalizer

    def init(key, env_params: EnvParams) -> TrainState:
        k_policy, k_value, k_env, key = jax.random.split(key, 4)
        params = NetworkParams(nets.policy_network.init(k_policy), nets.value_network.init(k_value))
        normalizer = running_statistics.init_state(specs.Array((spec.obs_size,), float_dtype()))
        k_env, k_clock = jax.random.split(k_env)
        env_state = jax.vmap(functools.partial(training_env.reset, cfg=cfg.task))(
            env_params, jax.random.split(k_env, cfg.num_envs)
        )
        env_state, normalizer = warm_up(env_params, env_state, normalizer, k_clock)
        return TrainState(
            params=params,
            normalizer=normalizer,
            opt_state=optimizer.init(params),
            env_state=env_state,
            key=key,
            iteration=jnp.zeros((), jnp.int32),
            overflow=jnp.any(env_state.overflow),
        )

    # ------------------------------------------------------------- rollout
    def forward(network, normalizer, params, obs, differentiable=True):
        """``network.apply``, by the SGD kernel where asked for and it applies."""
        return kernels.network_apply(
            network, normalizer, params, obs, enabled=use_kernel, differentiable=differentiable
        )

    def policy_sample(params, normalizer, obs, key):
        logits = forward(nets.policy_network, normalizer, params.policy, obs, differentiable=False)
        raw = dist.sample_no_postprocessing(logits, key)
        return raw, dist.log_prob(logits, raw), to_action_box(spec, dist.postprocess(raw))

    per_step_statistics = cfg.normalize_observations and cfg.observation_statistics == "step"
    # with per-step statistics the batch holds normalised observations, so SGD normalises by nothing
    identity = running_statistics.init_state(specs.Array((spec.obs_size,), float_dtype()))

    def member_slots(shape) -> jax.Array:
        """Every member's row of an [E, N] array, alive or not (``dead_rows="kept"``)."""
        return jnp.broadcast_to(jnp.arange(shape[-1]) > 0, shape)

    def counted_rows(state) -> jax.Array:
        """[E, N] rows of ``state.obs`` the observation statistics count."""
        if cfg.dead_rows == "kept":
            return member_slots(state.obs.shape[:-1])
        return jax.vmap(neighbours.alive_members)(state.swarm.alive)

    def unroll(params, normalizer, env_params, env_state, key):
        """``unroll_length`` steps of every environment: (env_state, normalizer,
        data [T, E, N, ...]); the normaliser changes only with per-step statistics."""

        def body(carry, _):
            state, norm, key = carry
            key, k_act = jax.random.split(key)
            obs, act_norm = state.obs, norm
            if per_step_statistics:  # Stable-Baselines3's VecNormalize: update, then normalise, every step
                norm = running_statistics.update(norm, obs, weights=counted_rows(state).astype(obs.dtype))
                obs, act_norm = running_statistics.normalize(obs, norm), identity
            raw, log_prob, action = policy_sample(params, act_norm, obs, k_act)
            new = env_step(env_params, state, action)
            valid, ended = new.valid, new.member_done | ~new.valid
            if cfg.dead_rows == "kept":
                # Stable-Baselines3's way on FlockVectorEnv: a removed member's slot goes on
                # (its observation and reward 0) until its swarm's episode ends, and counts
                valid = member_slots(valid.shape)
                ended = new.member_done | (~new.valid & (new.done & ~new.truncated)[:, None])
            # a drone's trajectory ends at its removal, at termination, and where it is not valid
            term = ended.astype(raw.dtype)
            trunc = (new.truncated[:, None] & ~new.member_done).astype(raw.dtype)
            reward = new.reward * cfg.reward_scaling  # brax's reward_scaling: the trainer's, not the task's
            data = (obs, raw, log_prob, reward, valid, term, trunc, new.done)
            return (new, norm, key), data

        (env_state, normalizer, _), data = jax.lax.scan(
            body, (env_state, normalizer, key), None, length=cfg.unroll_length
        )
        return env_state, normalizer, data

    # ---------------------------------------------------------------- loss
    # the entropy's normal draws made before the minibatch loop (see entropy_given_noise)
    draws_ahead = use_kernel and isinstance(dist, distribution.NormalTanhDistribution)

    def gae(values, bootstrap, mb: Batch):
        """Value targets and advantages [T, B*N] of ``mb`` under ``values`` [B, T, N]."""
        targets, advantages = masked_gae(
            rewards=time_major(mb.reward),
            values=time_major(values),
            bootstrap_value=bootstrap.reshape(-1),
            termination=time_major(mb.termination),
            truncation=time_major(mb.truncation),
            discount=cfg.discounting,
            gae_lambda=cfg.gae_lambda,
        )
        if cfg.advantages == "rollout":  # GAE's own advantage (Schulman et al. 2016), as SB3 and CleanRL
            advantages = (targets - time_major(values)) * (1.0 - time_major(mb.truncation))
        return targets, advantages

    def rollout_advantages(params, normalizer, batch: Batch) -> Batch:
        """``batch`` with advantages and targets from the values before SGD."""
        values = forward(nets.value_network, normalizer, params.value, batch.obs, differentiable=False)
        bootstrap = forward(nets.value_network, normalizer, params.value, batch.next_obs, differentiable=False)
        targets, advantages = gae(values, bootstrap, batch)
        b, t, n = values.shape
        back = lambda x: jnp.swapaxes(x.reshape(t, b, n), 0, 1)  # noqa: E731  [T, B*N] -> [B, T, N]
        return batch.replace(advantage=back(advantages), target=back(targets))

    def loss(params, normalizer, mb: Batch, key, noise=None):
        # noise: the entropy's normal draws made ahead (the SGD kernel's mode); None: brax's own draw
        logits = forward(nets.policy_network, normalizer, params.policy, mb.obs)
        values = forward(nets.value_network, normalizer, params.value, mb.obs)  # [B, T, N]
        if mb.advantage is None:  # brax's way: GAE under the current value network, per minibatch
            bootstrap = forward(nets.value_network, normalizer, params.value, mb.next_obs)  # [B, N]
            targets, advantages = gae(values, bootstrap, mb)
        else:
            targets, advantages = time_major(mb.target), time_major(mb.advantage)
        return ppo_loss(
            log_prob=time_major(dist.log_prob(logits, mb.raw_action)),
            old_log_prob=time_major(mb.log_prob),
            advantages=advantages,
            values=time_major(values),
            value_targets=targets,
            entropy=time_major(
                dist.entropy(logits, key) if noise is None else entropy_given_noise(dist, logits, noise)
            ),
            mask=time_major(mb.valid & (mb.truncation == 0)),
            clipping_epsilon=cfg.clipping_epsilon,
            vf_loss_coefficient=cfg.vf_loss_coefficient,
            entropy_cost=cfg.entropy_cost,
            normalize_advantage=cfg.normalize_advantage,
        )

    grad_fn = jax.grad(loss, has_aux=True)

    def sgd(params, opt_state, normalizer, batch: Batch, key):
        if cfg.minibatch_unit == "drone":
            batch = drone_columns(batch)
        per = batch.reward.shape[0] // cfg.num_minibatches  # rows of a minibatch (batch_size for "swarm")

        def minibatch_step(carry, xs):
            params, opt_state, key = carry
            mb, noise = xs
            key, k_loss = jax.random.split(key)
            grads, aux = grad_fn(params, normalizer, mb, k_loss, noise)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state, key), aux

        def epoch(carry, _):
            params, opt_state, key = carry
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(k_perm, batch.reward.shape[0])
            shuffled = jax.tree_util.tree_map(
                lambda x: x[perm].reshape((cfg.num_minibatches, per) + x.shape[1:]), batch
            )
            noise = None
            if draws_ahead:  # the k_loss keys minibatch_step will split, in its order
                keys, k = [], key
                for _ in range(cfg.num_minibatches):
                    k, k_loss = jax.random.split(k)
                    keys.append(k_loss)
                shape = batch.raw_action.shape[1:]
                noise = jnp.stack([jax.random.normal(k_loss, (per,) + shape) for k_loss in keys])
            return jax.lax.scan(minibatch_step, (params, opt_state, key), (shuffled, noise))

        (params, opt_state, _), aux = jax.lax.scan(
            epoch, (params, opt_state, key), None, length=cfg.num_updates_per_batch
        )
        return params, opt_state, jax.tree_util.tree_map(jnp.mean, aux)

    # ----------------------------------------------------------- iteration
    def iteration(state: TrainState, env_params: EnvParams):
        key, k_unroll, k_sgd = jax.random.split(state.key, 3)
        env_state = jax.vmap(functools.partial(training_env.refresh_start, cfg=cfg.task))(env_params, state.env_state)

        def collect(carry, k):
            env_state, norm = carry
            env_state, norm, data = unroll(state.params, norm, env_params, env_state, k)
            last = running_statistics.normalize(env_state.obs, norm) if per_step_statistics else env_state.obs
            return (env_state, norm), (data, last)

        (env_state, normalizer), (data, last_obs) = jax.lax.scan(
            collect, (env_state, state.normalizer), jax.random.split(k_unroll, cfg.unrolls_per_iteration)
        )
        obs, raw, log_prob, reward, valid, term, trunc, done = data  # each [U, T, E, N, ...]

        def trajectories(x):  # [U, T, E, ...] -> [U * E, T, ...]
            x = jnp.swapaxes(x, 1, 2)
            return x.reshape((-1,) + x.shape[2:])

        batch = Batch(
            obs=trajectories(obs),
            raw_action=trajectories(raw),
            log_prob=trajectories(log_prob),
            reward=trajectories(reward),
            valid=trajectories(valid),
            termination=trajectories(term),
            truncation=trajectories(trunc),
            next_obs=last_obs.reshape((-1,) + last_obs.shape[2:]),
        )
        if cfg.normalize_observations and not per_step_statistics:
            # brax's way: once per iteration, before SGD; statistics of valid member observations only
            normalizer = running_statistics.update(normalizer, batch.obs, weights=batch.valid.astype(obs.dtype))
        # with per-step statistics the batch is normalised already, each step by the statistics of its time
        sgd_normalizer = identity if per_step_statistics else normalizer
        if cfg.advantages == "rollout":
            batch = rollout_advantages(state.params, sgd_normalizer, batch)
        params, opt_state, losses = sgd(state.params, state.opt_state, sgd_normalizer, batch, k_sgd)
        n_valid = jnp.maximum(jnp.sum(batch.valid), 1)
        metrics = dict(losses)
        metrics.update(
            {
                "mean_reward": jnp.sum(batch.reward) / n_valid / cfg.reward_scaling,
                "alive_fraction": jnp.mean(valid[..., 1:]),
                "episodes": jnp.sum(done),
                "removals": jnp.sum(term * valid),
            }
        )
        new = TrainState(
            params=params,
            normalizer=normalizer,
            opt_state=opt_state,
            env_state=env_state,
            key=key,
            iteration=state.iteration + 1,
            overflow=state.overflow | jnp.any(env_state.overflow),
        )
        return new, metrics

    def iterations(state: TrainState, env_params: EnvParams, n: int):
        return jax.lax.scan(lambda s, _: iteration(s, env_params), state, None, length=n)

    def train(key, env_params: EnvParams):
        return iterations(init(key, env_params), env_params, cfg.num_iterations)

    return Trainer(
        init=init,
        iteration=iteration,
        iterations=iterations,
        train=train,
        networks=nets,
        cfg=cfg,
        loss=loss,
        unroll=unroll,
        rollout_advantages=rollout_advantages,
    )


def policy_from_state(cfg: PPOConfig, state: TrainState, deterministic: bool = True) -> NetworkPolicy:
    """The trained policy (a :class:`~jaxflock.learning.network_policy.NetworkPolicy`)."""
    return NetworkPolicy(
        normalizer=jax.device_get(state.normalizer),
        policy_params=jax.device_get(state.params.policy),
        approach=cfg.approach,
        policy_hidden=cfg.policy_hidden_layer_sizes,
        value_hidden=cfg.value_hidden_layer_sizes,
        deterministic=deterministic,
        network=cfg.networks,
    )
