"""PPO's losses for per-drone trajectories with masks, as pure functions.

Arrays are time-major, ``[T, B]``: T steps of B independent trajectories
(environments x drones flattened). Two kinds of trajectory end:

- ``termination[t] = 1``: the trajectory ended at step t (its drone was
  removed, or the episode ended, or the row is not a live member): nothing
  is bootstrapped beyond t.
- ``truncation[t] = 1``: the episode was cut at step t (time limit or SPEC 5
  truncation) while the drone flew on: transition t is not learned from and
  no value flows across it.

``valid`` masks rows that are not real transitions (the leader, drones
already removed); a masked entry enters no sum (``where``, never a product,
so an inf or NaN there cannot leak in).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def masked_gae(
    *,
    rewards: jax.Array,
    values: jax.Array,
    bootstrap_value: jax.Array,
    termination: jax.Array,
    truncation: jax.Array,
    discount: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation over [T, B] trajectories.

    With ``v'_t`` the next value (``values[t + 1]``, or ``bootstrap_value`` after
    the last step), ``c_t = 1 - truncation[t]`` and ``d_t = 1 - termination[t]``::

        delta_t = c_t * (r_t + discount * d_t * v'_t - v_t)
        A_t     = delta_t + discount * gae_lambda * d_t * c_t * A_{t+1}
        target_t = A_t + v_t
        adv_t   = c_t * (r_t + discount * d_t * target_{t+1} - v_t)

    (``target_{T}`` is ``bootstrap_value``), the same estimator as
    ``brax.training.agents.ppo.losses.compute_gae``.

    Returns:
      value targets [T, B] and advantages [T, B], both without gradient.
    """
    cont = 1.0 - truncation
    alive = 1.0 - termination
    next_values = jnp.concatenate([values[1:], bootstrap_value[None]], axis=0)
    deltas = cont * (rewards + discount * alive * next_values - values)

    def back(acc, x):
        delta, a, c = x
        acc = delta + discount * a * c * gae_lambda * acc
        return acc, acc

    _, acc = jax.lax.scan(back, jnp.zeros_like(bootstrap_value), (deltas, alive, cont), reverse=True)
    targets = acc + values
    next_targets = jnp.concatenate([targets[1:], bootstrap_value[None]], axis=0)
    advantages = cont * (rewards + discount * alive * next_targets - values)
    return jax.lax.stop_gradient(targets), jax.lax.stop_gradient(advantages)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``x`` over the entries where ``mask`` holds (0 if none)."""
    count = jnp.maximum(jnp.sum(mask), 1).astype(x.dtype)
    return jnp.sum(jnp.where(mask, x, 0.0)) / count


def ppo_loss(
    *,
    log_prob: jax.Array,
    old_log_prob: jax.Array,
    advantages: jax.Array,
    values: jax.Array,
    value_targets: jax.Array,
    entropy: jax.Array,
    mask: jax.Array,
    clipping_epsilon: float,
    vf_loss_coefficient: float,
    entropy_cost: float,
    normalize_advantage: bool = True,
) -> tuple[jax.Array, dict]:
    """The clipped PPO objective over the entries where ``mask`` holds.

    All arrays [T, B]. ``mask`` is valid & not truncated. With advantages
    normalised over the mask (mean 0, variance 1) when ``normalize_advantage``::

        ratio  = exp(log_prob - old_log_prob)
        policy = -mean(min(ratio * A, clip(ratio, 1 - eps, 1 + eps) * A))
        value  = vf_loss_coefficient * 0.5 * mean((target - v) ** 2)
        total  = policy + value - entropy_cost * mean(entropy)

    Returns:
      the total loss and a dict of its parts (and ``valid_samples``).
    """
    mean = lambda x: masked_mean(x, mask)  # noqa: E731
    if normalize_advantage:
        mu = mean(advantages)
        advantages = (advantages - mu) * jax.lax.rsqrt(mean((advantages - mu) ** 2) + 1e-8)
    ratio = jnp.exp(log_prob - old_log_prob)
    clipped = jnp.clip(ratio, 1 - clipping_epsilon, 1 + clipping_epsilon)
    policy_loss = -mean(jnp.minimum(ratio * advantages, clipped * advantages))
    value_loss = vf_loss_coefficient * 0.5 * mean((value_targets - values) ** 2)
    entropy_mean = mean(entropy)
    total = policy_loss + value_loss - entropy_cost * entropy_mean
    return total, {
        "policy_loss": policy_loss,
        "value_loss": value_loss,
        "entropy": entropy_mean,
        "valid_samples": jnp.sum(mask).astype(values.dtype),
    }


def entropy_given_noise(dist, logits: jax.Array, noise: jax.Array) -> jax.Array:
    """brax's ``dist.entropy(logits, key)``, its own terms, with its normal
    draw ``noise = jax.random.normal(key, [..., action_size])`` passed in: the
    Gaussian's entropy plus the postprocessor's log-Jacobian at the draw (the
    tanh's for ``NormalTanhDistribution``, zero for the unsquashed Gaussian's
    identity). Drawn inside the gradient, XLA recomputes the inverse-erf
    sampling in every fusion of the backward pass (a tenth of an SGD step);
    drawn ahead, before the minibatch loop, it is read from memory. The same
    function and the same draw; the order of its rounding may differ, so it
    goes with the SGD kernel."""
    normal = dist.create_dist(logits)
    jacobian = dist._postprocessor.forward_log_det_jacobian(noise * normal.scale + normal.loc)
    return jnp.sum(normal.entropy() + jacobian, axis=-1)
