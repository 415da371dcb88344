"""Masked GAE and the masked PPO loss against values computed by hand.

A 3-step, 3-drone example (time-major [T=3, B=3]):

- drone 0 (the leader row): never valid; its entries are garbage and must not matter;
- drone 1: flies all 3 steps; the episode is truncated at step 2 (time limit);
- drone 2: is removed at step 1 (termination), so step 2 is not valid.

discount 0.5, gae_lambda 0.5.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxflock.learning.losses import masked_gae, masked_mean, ppo_loss

G, L = 0.5, 0.5
rewards = np.array([[9e9, 1.0, 2.0], [-9e9, 3.0, -10.0], [7e7, 5.0, 0.0]])
values = np.array([[1e3, 4.0, 6.0], [1e3, 2.0, 8.0], [1e3, 6.0, 0.0]])
bootstrap = np.array([1e3, 10.0, 0.0])
termination = np.array([[1.0, 0, 0], [1.0, 0, 1.0], [1.0, 0, 1.0]])  # leader row: always ended
truncation = np.array([[0.0, 0, 0], [0.0, 0, 0], [0.0, 1.0, 0]])
valid = np.array([[False, True, True], [False, True, True], [False, True, False]])


def gae():
    return masked_gae(
        rewards=jnp.asarray(rewards),
        values=jnp.asarray(values),
        bootstrap_value=jnp.asarray(bootstrap),
        termination=jnp.asarray(termination),
        truncation=jnp.asarray(truncation),
        discount=G,
        gae_lambda=L,
    )


def test_gae_by_hand():
    targets, adv = (np.asarray(x) for x in gae())
    # drone 1: step 2 is truncated: delta_2 = 0, A_2 = 0, target_2 = v_2 = 6, adv_2 = 0
    #   step 1: delta_1 = 3 + 0.5 * 6 - 2 = 4;  A_1 = 4 + 0.25 * 1 * 0 * A_2 = 4  (no value across the cut)
    #           target_1 = 6;  adv_1 = 3 + 0.5 * target_2 - 2 = 3 + 3 - 2 = 4
    #   step 0: delta_0 = 1 + 0.5 * 2 - 4 = -2; A_0 = -2 + 0.25 * A_1 = -1; target_0 = 3
    #           adv_0 = 1 + 0.5 * target_1 - 4 = 1 + 3 - 4 = 0
    np.testing.assert_allclose(targets[:, 1], [3.0, 6.0, 6.0], atol=1e-6)
    np.testing.assert_allclose(adv[:, 1], [0.0, 4.0, 0.0], atol=1e-6)
    # drone 2: terminated at step 1 (removed, reward -10): nothing beyond is bootstrapped
    #   step 2 (after the end, terminated): delta_2 = 0 - 0 = 0, target_2 = 0
    #   step 1: delta_1 = -10 - 8 = -18, A_1 = -18, target_1 = -10, adv_1 = -10 - 8 = -18
    #   step 0: delta_0 = 2 + 0.5 * 8 - 6 = 0; A_0 = 0 + 0.25 * (-18) = -4.5; target_0 = 1.5
    #           adv_0 = 2 + 0.5 * target_1 - 6 = 2 - 5 - 6 = -9
    np.testing.assert_allclose(targets[:, 2], [1.5, -10.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(adv[:, 2], [-9.0, -18.0, 0.0], atol=1e-6)


def test_gae_agrees_with_brax_compute_gae():
    from brax.training.agents.ppo.losses import compute_gae

    rng = np.random.default_rng(0)
    t, b = 7, 5
    args = dict(
        rewards=rng.normal(size=(t, b)),
        values=rng.normal(size=(t, b)),
        bootstrap_value=rng.normal(size=b),
        termination=(rng.random((t, b)) < 0.2).astype(float),
        truncation=(rng.random((t, b)) < 0.2).astype(float),
    )
    ours = masked_gae(**{k: jnp.asarray(v, jnp.float32) for k, v in args.items()}, discount=0.9, gae_lambda=0.8)
    theirs = compute_gae(
        truncation=jnp.asarray(args["truncation"], jnp.float32),
        termination=jnp.asarray(args["termination"], jnp.float32),
        rewards=jnp.asarray(args["rewards"], jnp.float32),
        values=jnp.asarray(args["values"], jnp.float32),
        bootstrap_value=jnp.asarray(args["bootstrap_value"], jnp.float32),
        lambda_=0.8,
        discount=0.9,
    )
    for a, b_ in zip(ours, theirs):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b_), rtol=1e-6, atol=1e-6)


def test_masked_mean_ignores_masked_infinities():
    x = jnp.asarray([[1.0, jnp.inf], [3.0, jnp.nan]])
    m = jnp.asarray([[True, False], [True, False]])
    assert float(masked_mean(x, m)) == 2.0
    assert float(masked_mean(x, jnp.zeros_like(m))) == 0.0


def loss(log_prob, normalize=False, **kw):
    targets, adv = gae()
    mask = valid & (truncation == 0)
    args = dict(
        log_prob=jnp.asarray(log_prob),
        old_log_prob=jnp.zeros((3, 3)),
        advantages=adv,
        values=jnp.asarray(values),
        value_targets=targets,
        entropy=jnp.asarray(np.full((3, 3), 0.7)),
        mask=jnp.asarray(mask),
        clipping_epsilon=0.2,
        vf_loss_coefficient=0.5,
        entropy_cost=0.01,
        normalize_advantage=normalize,
    )
    args.update(kw)
    return ppo_loss(**args)


def test_ppo_loss_by_hand():
    # learned-from entries (valid and not truncated): d1 s0, d1 s1, d2 s0, d2 s1 -> 4 samples
    #   advantages 0, 4, -9, -18; value errors (target - v): 3-4 = -1, 6-2 = 4, 1.5-6 = -4.5, -10-8 = -18
    # ratios: d1 s1 = 1.5 (clipped to 1.2: min(1.5 * 4, 1.2 * 4) = 4.8), d2 s1 = 0.5 (clipped to 0.8:
    # min(0.5 * -18, 0.8 * -18) = -14.4, the pessimistic side), the others 1
    log_prob = np.zeros((3, 3))
    log_prob[1, 1] = np.log(1.5)
    log_prob[1, 2] = np.log(0.5)
    log_prob[0, 0] = 50.0  # the leader's row: masked, must not matter
    total, parts = loss(log_prob)
    # surrogate: d1 s0: 1 * 0 = 0; d1 s1: min(1.5 * 4, 1.2 * 4) = 4.8; d2 s0: -9; d2 s1: -14.4
    policy = -(0 + 4.8 - 9 - 14.4) / 4
    value = 0.5 * 0.5 * (1 + 16 + 20.25 + 324) / 4
    assert float(parts["policy_loss"]) == pytest.approx(policy, abs=1e-5)
    assert float(parts["value_loss"]) == pytest.approx(value, abs=1e-4)
    assert float(parts["entropy"]) == pytest.approx(0.7, abs=1e-6)
    assert float(parts["valid_samples"]) == 4
    assert float(total) == pytest.approx(policy + value - 0.01 * 0.7, abs=1e-4)


def test_advantage_normalisation_uses_only_the_mask():
    # normalised over the 4 samples: mean -5.75, variance ((5.75)^2 + 9.75^2 + 3.25^2 + 12.25^2) / 4
    mu = -5.75
    sd = np.sqrt((5.75**2 + 9.75**2 + 3.25**2 + 12.25**2) / 4)
    a = (np.array([0.0, 4.0, -9.0, -18.0]) - mu) / sd
    _, parts = loss(np.zeros((3, 3)), normalize=True)  # ratios 1: surrogate = advantage
    assert float(parts["policy_loss"]) == pytest.approx(-a.mean(), abs=1e-5)  # 0 up to rounding
    log_prob = np.zeros((3, 3))
    log_prob[1, 1] = np.log(1.1)  # inside the clip range: surrogate 1.1 * a
    _, parts = loss(log_prob, normalize=True)
    expected = -(a[0] + 1.1 * a[1] + a[2] + a[3]) / 4
    assert float(parts["policy_loss"]) == pytest.approx(expected, abs=1e-5)


def test_rollout_advantages_are_lambda_returns_less_values():
    # advantages="rollout" uses targets - values: with no ends, the lambda-return of
    # Sutton and Barto written out as the weighted sum of n-step returns, less v_t
    rng = np.random.default_rng(3)
    t_len, gamma, lam = 6, 0.9, 0.8
    r = rng.normal(size=(t_len, 1))
    v = rng.normal(size=(t_len, 1))
    boot = rng.normal(size=(1,))
    zeros = np.zeros((t_len, 1))
    targets, _ = masked_gae(
        rewards=jnp.asarray(r),
        values=jnp.asarray(v),
        bootstrap_value=jnp.asarray(boot),
        termination=jnp.asarray(zeros),
        truncation=jnp.asarray(zeros),
        discount=gamma,
        gae_lambda=lam,
    )
    vs = np.concatenate([v[:, 0], boot])

    def n_step(t, n):  # r_t + ... + gamma^(n-1) r_{t+n-1} + gamma^n v_{t+n}
        return sum(gamma**k * r[t + k, 0] for k in range(n)) + gamma**n * vs[t + n]

    for t in range(t_len):
        left = t_len - t
        lam_return = (1 - lam) * sum(lam ** (n - 1) * n_step(t, n) for n in range(1, left)) + lam ** (
            left - 1
        ) * n_step(t, left)
        np.testing.assert_allclose(float(targets[t, 0]) - v[t, 0], lam_return - v[t, 0], rtol=1e-5, atol=1e-5)
