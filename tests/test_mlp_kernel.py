"""The CPU SGD kernel (the networks' forward and backward as XLA FFI custom
calls) against independent oracles: brax's own MLP, a float64 numpy forward
and backward written out by hand, and PPO training with and without it."""

import dataclasses
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxflock.learning.networks import MLPNetworks, make_networks
from jaxflock.learning.ppo import PPOConfig, build_env_params, entropy_given_noise, make_train
from jaxflock.native import mlp_kernel

# CI machines have a compiler: there a missing kernel is a failure, not a skip
pytestmark = pytest.mark.skipif(
    not mlp_kernel.available() and not os.environ.get("CI"), reason="no C++ compiler on this machine"
)


def brax_mlp(widths, seed=0):
    """A brax MLP (SiLU hidden layers, linear output) of the given widths, as PPO builds it."""
    from brax.training import networks

    module = networks.MLP(layer_sizes=list(widths[1:]), activation=jax.nn.silu)
    params = module.init(jax.random.PRNGKey(seed), jnp.zeros((1, widths[0])))
    # non-zero biases, so that a bias dropped or misplaced shows
    params = jax.tree_util.tree_map(
        lambda p: p + 0.1 * jax.random.normal(jax.random.PRNGKey(seed + 1), p.shape), params
    )
    return module, params


def numpy_forward_backward(params, x, dy):
    """float64 by hand: y of the MLP, the gradient of sum(y * dy) per parameter,
    and per parameter the largest sum of the terms' magnitudes over the rows
    (what a float32 sum's rounding error is proportional to)."""
    layers = params["params"]
    ws = [np.asarray(layers[f"hidden_{i}"]["kernel"], np.float64) for i in range(len(layers))]
    bs = [np.asarray(layers[f"hidden_{i}"]["bias"], np.float64) for i in range(len(layers))]
    a, acts, zs = np.asarray(x, np.float64), [], []
    for i, (w, b) in enumerate(zip(ws, bs)):
        acts.append(a)
        z = a @ w + b
        zs.append(z)
        a = z / (1.0 + np.exp(-z)) if i < len(ws) - 1 else z
    delta = np.asarray(dy, np.float64)
    grads, magnitude = {}, {}
    for i in reversed(range(len(ws))):
        grads[f"hidden_{i}"] = {"kernel": acts[i].T @ delta, "bias": delta.sum(0)}
        magnitude[f"hidden_{i}"] = {
            "kernel": np.max(np.abs(acts[i]).T @ np.abs(delta)),
            "bias": np.max(np.abs(delta).sum(0)),
        }
        if i:
            s = 1.0 / (1.0 + np.exp(-zs[i - 1]))
            delta = (delta @ ws[i].T) * (s + zs[i - 1] * s * (1.0 - s))
    return a, {"params": grads}, {"params": magnitude}


WIDTHS = [(13, 64, 64, 6), (13, 64, 64, 1), (67, 64, 64, 6), (5, 16, 4), (16, 32, 48, 16, 10)]


@pytest.mark.parametrize("widths", WIDTHS)
@pytest.mark.parametrize("rows", [1, 37, 1500])
def test_forward_equals_brax_mlp(widths, rows):
    module, params = brax_mlp(widths)
    x = jax.random.normal(jax.random.PRNGKey(3), (rows, widths[0]))
    expect = module.apply(params, x)
    got = jax.jit(mlp_kernel.mlp)(params, x)
    assert got.shape == expect.shape == (rows, widths[-1])
    np.testing.assert_allclose(np.asarray(got), np.asarray(expect), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("widths", WIDTHS)
def test_gradient_is_as_close_to_float64_as_xlas(widths):
    """Against a float64 backward by hand: the kernel's float32 gradient is no
    further from it than XLA's float32 gradient, up to twice that plus 4 ulps of
    the summed magnitudes (a float32 sum's error scales with them, not with the
    sum: XLA's tree of partial sums can be luckier on a sum that cancels)."""
    module, params = brax_mlp(widths, seed=5)
    rows = 2000  # four chunks of 512 and a part: the chunked sums are exercised
    x = jax.random.normal(jax.random.PRNGKey(6), (rows, widths[0]))
    dy = jax.random.normal(jax.random.PRNGKey(7), (rows, widths[-1]))
    y64, g64, magnitude = numpy_forward_backward(params, x, dy)
    g_xla = jax.jit(jax.grad(lambda p: jnp.sum(module.apply(p, x) * dy)))(params)
    g_kernel = jax.jit(jax.grad(lambda p: jnp.sum(mlp_kernel.mlp(p, x) * dy)))(params)
    for path, want in jax.tree_util.tree_leaves_with_path(g64):
        name = jax.tree_util.keystr(path)
        xla = np.asarray(_at(g_xla, path), np.float64)
        kernel = np.asarray(_at(g_kernel, path), np.float64)
        assert kernel.shape == want.shape, name
        terms = _at(magnitude, path)
        err_xla, err_kernel = np.max(np.abs(xla - want)), np.max(np.abs(kernel - want))
        assert err_kernel <= 2 * err_xla + 4 * np.finfo(np.float32).eps * terms, (name, err_kernel, err_xla, terms)
    np.testing.assert_allclose(np.asarray(mlp_kernel.mlp(params, x)), y64, rtol=1e-5, atol=1e-5)


def _at(tree, path):
    for key in path:
        tree = tree[key.key]
    return tree


def test_extreme_inputs_stay_finite_and_match():
    """Pre-activations of +-1000: the sigmoid saturates (SiLU -> z or 0) without inf or NaN."""
    module, params = brax_mlp((4, 16, 3))
    x = jnp.array([[1000.0, -1000.0, 0.0, 5.0], [-1000.0, 1000.0, 1e-30, -5.0], [0.0, 0.0, 0.0, 0.0]])
    dy = jnp.ones((3, 3))
    got = mlp_kernel.mlp(params, x)
    np.testing.assert_allclose(np.asarray(got), np.asarray(module.apply(params, x)), rtol=1e-5, atol=1e-4)
    grad = jax.grad(lambda p: jnp.sum(mlp_kernel.mlp(p, x) * dy))(params)
    want = jax.grad(lambda p: jnp.sum(module.apply(p, x) * dy))(params)
    for a, b in zip(jax.tree_util.tree_leaves(grad), jax.tree_util.tree_leaves(want)):
        assert np.isfinite(np.asarray(a)).all()
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-3)


def test_leading_dimensions_and_vmapped_networks_equal_one_at_a_time():
    """[B, T, N, d] inputs, and a vmap over seeds (another network per seed):
    each equals the network alone, bit for bit."""
    module, _ = brax_mlp((13, 64, 64, 6))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    params = jax.vmap(lambda k: module.init(k, jnp.zeros((1, 13))))(keys)
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 4, 5, 7, 13))
    dy = jax.random.normal(jax.random.PRNGKey(2), (3, 4, 5, 7, 6))

    def value_and_grad(p, xi, dyi):
        return jax.value_and_grad(lambda q: jnp.sum(mlp_kernel.mlp(q, xi) * dyi))(p)

    both = jax.jit(jax.vmap(value_and_grad))(params, x, dy)
    for s in range(3):
        one = jax.jit(value_and_grad)(jax.tree_util.tree_map(lambda a: a[s], params), x[s], dy[s])
        for a, b in zip(jax.tree_util.tree_leaves(both), jax.tree_util.tree_leaves(one)):
            np.testing.assert_array_equal(np.asarray(a)[s], np.asarray(b))
    assert mlp_kernel.mlp(jax.tree_util.tree_map(lambda a: a[0], params), x[0]).shape == (4, 5, 7, 6)


@pytest.mark.parametrize("widths", WIDTHS)
def test_inference_is_the_training_forward_bit_for_bit(widths):
    """The inference call (no residuals) gives the training forward's numbers
    exactly, and so brax's MLP to float32 rounding."""
    module, params = brax_mlp(widths)
    x = jax.random.normal(jax.random.PRNGKey(3), (4, 37, widths[0]))
    got = jax.jit(mlp_kernel.infer)(params, x)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(jax.jit(mlp_kernel.mlp)(params, x)))
    np.testing.assert_allclose(np.asarray(got), np.asarray(module.apply(params, x)), rtol=1e-5, atol=1e-5)


def test_inference_vmapped_over_environments_seeds_or_both_equals_one_at_a_time():
    """One network over vmapped environments (its parameters not copied), one
    network per seed, a seed's network over a shared input, and a vmap of a
    vmap: each output row equals the call on that batch alone, bit for bit."""
    module, _ = brax_mlp((13, 64, 64, 6))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    seeds = jax.vmap(lambda k: module.init(k, jnp.zeros((1, 13))))(keys)
    one = jax.tree_util.tree_map(lambda a: a[0], seeds)
    x = jax.random.normal(jax.random.PRNGKey(1), (3, 5, 30, 13))
    alone = jax.jit(mlp_kernel.infer)
    envs = jax.jit(jax.vmap(lambda xi: mlp_kernel.infer(one, xi)))(x[0])
    per_seed = jax.jit(jax.vmap(mlp_kernel.infer))(seeds, x[:, 0])
    shared_x = jax.jit(jax.vmap(lambda p: mlp_kernel.infer(p, x[0, 0])))(seeds)
    nested = jax.jit(jax.vmap(lambda p, xs: jax.vmap(lambda xi: mlp_kernel.infer(p, xi))(xs)))(seeds, x)
    pick = lambda s: jax.tree_util.tree_map(lambda a: a[s], seeds)  # noqa: E731
    for e in range(5):
        np.testing.assert_array_equal(np.asarray(envs[e]), np.asarray(alone(one, x[0, e])))
    for s in range(3):
        np.testing.assert_array_equal(np.asarray(per_seed[s]), np.asarray(alone(pick(s), x[s, 0])))
        np.testing.assert_array_equal(np.asarray(shared_x[s]), np.asarray(alone(pick(s), x[0, 0])))
        for e in range(5):
            np.testing.assert_array_equal(np.asarray(nested[s, e]), np.asarray(alone(pick(s), x[s, e])))


def test_input_is_a_constant_and_bad_widths_are_named():
    module, params = brax_mlp((5, 16, 4))
    x = jnp.ones((3, 5))
    assert not np.asarray(jax.grad(lambda v: jnp.sum(mlp_kernel.mlp(params, v)))(x)).any()
    with pytest.raises(ValueError, match="takes 5 inputs, the observation has 6"):
        mlp_kernel.mlp(params, jnp.ones((3, 6)))
    assert mlp_kernel.fits((13, 64, 64, 6)) and not mlp_kernel.fits((13, 60, 64, 6))
    assert not mlp_kernel.fits((13, 512, 6))


# ------------------------------------------------------------------ in PPO
TINY = dict(
    approach="vector2",
    num_envs=8,
    batch_size=8,
    num_minibatches=2,
    unroll_length=10,
    episode_length=200,
    policy_hidden_layer_sizes=(16, 16),
    value_hidden_layer_sizes=(16, 16),
    num_timesteps=1,
)


def _iterations(cfg, n):
    train = make_train(cfg)
    params = build_env_params(cfg)
    state = jax.jit(train.init)(jax.random.PRNGKey(0), params)
    run = jax.jit(lambda s: train.iterations(s, params, n))
    return run, state


@pytest.mark.parametrize("parametrisation", ["gaussian", "tanh"])
def test_the_policy_of_either_parametrisation_by_the_kernel_is_braxs(parametrisation):
    """The kernel's ``apply`` against brax's own policy module (the Gaussian's
    MLP, mean layer and learned log std; the tanh policy's MLP): outputs to
    float32 rounding, and the log-likelihood's gradient in every parameter,
    the log std included."""
    from brax.training.acme import running_statistics, specs

    nets = MLPNetworks((16, 16), (16, 16), parametrisation=parametrisation)(12, 3)
    params = nets.policy_network.init(jax.random.PRNGKey(0))
    # off their initial values (the Gaussian's log std starts at 0, its mean layer near 0)
    params = jax.tree_util.tree_map(lambda p: p + 0.3 * jax.random.normal(jax.random.PRNGKey(1), p.shape), params)
    stats = running_statistics.init_state(specs.Array((12,), jnp.float32))
    stats = running_statistics.update(stats, 2.0 + 3.0 * jax.random.normal(jax.random.PRNGKey(2), (64, 12)))
    x = 2.0 + 3.0 * jax.random.normal(jax.random.PRNGKey(3), (257, 12))
    assert mlp_kernel.applies(params, x)
    ref = nets.policy_network.apply(stats, params, x)
    got = mlp_kernel.apply(nets.policy_network, stats, params, x)
    assert jax.tree_util.tree_structure(ref) == jax.tree_util.tree_structure(got)
    for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-5)
    dist = nets.parametric_action_distribution
    actions = 0.5 * jax.random.normal(jax.random.PRNGKey(4), (257, 3))

    def loss(apply):
        return lambda q: jnp.sum(dist.log_prob(apply(q), actions))

    g_ref = jax.grad(loss(lambda q: nets.policy_network.apply(stats, q, x)))(params)
    g_got = jax.grad(loss(lambda q: mlp_kernel.apply(nets.policy_network, stats, q, x)))(params)
    for a, b in zip(jax.tree_util.tree_leaves(g_ref), jax.tree_util.tree_leaves(g_got)):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        assert np.max(np.abs(a - b)) <= 1e-5 * max(np.max(np.abs(a)), 1.0), np.max(np.abs(a - b))
    if parametrisation == "gaussian":  # the log std is learned: its gradient is not zero
        assert np.max(np.abs(np.asarray(g_got["params"]["std_logparam"]["log_value"]))) > 1e-3


@pytest.mark.parametrize("parametrisation", ["gaussian", "tanh"])
def test_ppo_with_the_kernel_tracks_ppo_without_and_repeats_bit_for_bit(parametrisation):
    """Both networks' calls in one program (they run at once on XLA's pool: the
    kernel must not wait on pool threads another call holds). One iteration with
    and without it from the same state: the same update to float rounding; the
    same seed twice: identical."""
    cfg = PPOConfig(**TINY, network_factory=MLPNetworks((16, 16), (16, 16), parametrisation=parametrisation))
    runs = {}
    for flag in (False, True, True):
        run, state = _iterations(dataclasses.replace(cfg, sgd_kernel=flag), 1)
        new, metrics = run(state)
        runs.setdefault(flag, []).append((new, metrics))
    ((plain, _),) = runs[False]
    (fast, m_fast), (again, _) = runs[True]
    for a, b in zip(jax.tree_util.tree_leaves(fast.params), jax.tree_util.tree_leaves(again.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    moved = 0.0
    for a, b, c in zip(
        jax.tree_util.tree_leaves(fast.params),
        jax.tree_util.tree_leaves(plain.params),
        jax.tree_util.tree_leaves(_iterations(cfg, 0)[1].params),
    ):
        a, b, c = (np.asarray(v, np.float64) for v in (a, b, c))
        assert np.isfinite(a).all()
        # the update itself (b - c) is reproduced to a small fraction of its size
        assert np.max(np.abs(a - b)) <= 1e-3 * max(np.max(np.abs(b - c)), 1e-6), np.max(np.abs(a - b))
        moved = max(moved, np.max(np.abs(b - c)))
    assert moved > 1e-4  # the iteration did update the networks
    assert all(np.isfinite(np.asarray(v)).all() for v in jax.tree_util.tree_leaves(m_fast))


def test_entropy_draws_made_ahead_are_the_losss_own_draws():
    """With widths the kernel does not take, sgd_kernel leaves only the entropy's
    draws made ahead of the minibatch loop: the update is PPO's without it (measured
    bit for bit; another key for the draws moves it by 4e-3 of its size)."""
    base = dict(TINY, policy_hidden_layer_sizes=(12, 12), value_hidden_layer_sizes=(12, 12))
    results = {}
    for flag in (False, True):
        run, state = _iterations(PPOConfig(**base, sgd_kernel=flag), 1)
        results[flag] = run(state)[0].params
    for a, b, c in zip(
        jax.tree_util.tree_leaves(results[True]),
        jax.tree_util.tree_leaves(results[False]),
        jax.tree_util.tree_leaves(state.params),
    ):
        a, b, c = (np.asarray(v, np.float64) for v in (a, b, c))
        assert np.max(np.abs(a - b)) <= 1e-4 * max(np.max(np.abs(b - c)), 1e-9)


def test_the_program_calls_the_kernel_only_when_asked():
    texts = {}
    for flag in (False, True):
        cfg = PPOConfig(**TINY, sgd_kernel=flag)
        train = make_train(cfg)
        params = build_env_params(cfg)
        state = jax.jit(train.init)(jax.random.PRNGKey(0), params)
        texts[flag] = jax.jit(lambda s: train.iterations(s, params, 1)).lower(state).as_text()
    for target in (mlp_kernel.FORWARD, mlp_kernel.BACKWARD, mlp_kernel.INFER):  # INFER: the rollouts' policy
        assert target not in texts[False] and target in texts[True], target
    # widths the kernel does not take: brax's networks
    cfg = PPOConfig(
        **dict(TINY, policy_hidden_layer_sizes=(12, 12), value_hidden_layer_sizes=(12, 12)), sgd_kernel=True
    )
    train = make_train(cfg)
    params = build_env_params(cfg)
    state = jax.jit(train.init)(jax.random.PRNGKey(0), params)
    text = jax.jit(lambda s: train.iterations(s, params, 1)).lower(state).as_text()
    assert mlp_kernel.FORWARD not in text and mlp_kernel.INFER not in text


@pytest.mark.parametrize("parametrisation", ["tanh", "gaussian"])
def test_entropy_given_noise_is_braxs_entropy(parametrisation):
    """The kernel's companion in the loss: brax's entropy and its gradient, with
    the same draw, for the tanh-Gaussian (with its log-Jacobian) and the plain
    Gaussian (without: a tanh term there was a wrong entropy bonus)."""
    dist = make_networks("vector2", MLPNetworks((16, 16), (16, 16), parametrisation=parametrisation))
    dist = dist.parametric_action_distribution
    raw = jax.random.normal(jax.random.PRNGKey(0), (4, 5, 6))
    if parametrisation == "tanh":
        logits = raw
    else:  # the Gaussian policy's output: (mean, std)
        logits = (raw[..., :3], jnp.exp(0.3 * raw[..., 3:]))
    key = jax.random.PRNGKey(1)
    noise = jax.random.normal(key, (4, 5, 3))
    for fn in (lambda f: f, jax.grad):
        want = jax.jit(fn(lambda lg: jnp.sum(dist.entropy(lg, key) ** 2)))(logits)
        got = jax.jit(fn(lambda lg: jnp.sum(entropy_given_noise(dist, lg, noise) ** 2)))(logits)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)


def test_config_records_the_kernel_only_when_on():
    off, on = PPOConfig(), PPOConfig(sgd_kernel=True)
    assert "sgd_kernel" not in off.to_json()  # configs saved before the field stay equal
    assert on.to_json()["sgd_kernel"] is True
    assert PPOConfig.from_json(on.to_json()) == on and PPOConfig.from_json(off.to_json()) == off
    with pytest.raises(ValueError, match="sgd_kernel must be true or false, got 'yes'"):
        PPOConfig(sgd_kernel="yes")


def test_a_kernel_run_resumes_only_with_the_kernel(tmp_path):
    from jaxflock.learning.run import train

    cfg = PPOConfig(**dict(TINY, num_timesteps=1), sgd_kernel=True)
    cfg = dataclasses.replace(cfg, num_timesteps=cfg.drone_steps_per_iteration)
    run_dir = str(tmp_path / "run")
    train(cfg, run_dir, quiet=True)
    assert '"sgd_kernel": true' in open(os.path.join(run_dir, "config.json")).read()
    longer = dataclasses.replace(cfg, num_timesteps=2 * cfg.drone_steps_per_iteration)
    with pytest.raises(ValueError, match="different configuration.*sgd_kernel"):
        train(dataclasses.replace(longer, sgd_kernel=False), run_dir, resume=True, quiet=True)
    train(longer, run_dir, resume=True, quiet=True)
    assert len(open(os.path.join(run_dir, "metrics.csv")).read().strip().splitlines()) == 1 + 2


def test_cli_flag_sets_the_config():
    from jaxflock import cli

    args = cli.build_parser().parse_args(["train", "--approach", "vector2", "--out", "x", "--sgd-kernel"])
    assert cli.train_config(args).sgd_kernel is True
    args = cli.build_parser().parse_args(["train", "--approach", "vector2", "--out", "x"])
    assert cli.train_config(args).sgd_kernel is False


def test_a_missing_compiler_falls_back_to_brax_networks(tmp_path):
    script = (
        "import jax\n"
        "from jaxflock.native import mlp_kernel\n"
        "from jaxflock.learning.ppo import PPOConfig, build_env_params, entropy_given_noise, make_train\n"
        f"cfg = PPOConfig(**{TINY!r}, sgd_kernel=True)\n"
        "train = make_train(cfg)\n"
        "params = build_env_params(cfg)\n"
        "state = jax.jit(train.init)(jax.random.PRNGKey(0), params)\n"
        "text = jax.jit(lambda s: train.iterations(s, params, 1)).lower(state).as_text()\n"
        "print(mlp_kernel.available(), mlp_kernel.FORWARD in text)\n"
    )
    env = dict(
        os.environ,
        CXX=str(tmp_path / "no-such-compiler"),
        XDG_CACHE_HOME=str(tmp_path / "cache"),
        TF_CPP_MIN_LOG_LEVEL="3",
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["False", "False"]
    notes = [line for line in proc.stderr.splitlines() if "SGD kernel" in line]
    assert len(notes) == 1 and "using brax's networks" in notes[0], proc.stderr[-2000:]


def test_networks_of_every_trainer_fit_the_kernel():
    """The shipped recipes' 2 x 64 networks for every approach are the kernel's case."""
    for approach in ("weights", "vector1", "vector2", "yawpitch"):
        nets = make_networks(approach, (64, 64), (64, 64))
        for net in (nets.policy_network, nets.value_network):
            assert mlp_kernel.fits(mlp_kernel.layer_widths(net.init(jax.random.PRNGKey(0))))
