"""The policy and value networks' forward and backward passes in PPO's SGD as a
hand-written CPU kernel (two XLA FFI custom calls, ``mlp_kernel.cc``).

A PPO minibatch runs both 2 x 64 SiLU networks forward and backward over
38,400 rows (64 trajectories x 20 steps x 30 drones). XLA's CPU code spreads
that over many fusions: the activations are transposed for the weight
gradients, which reach half the matmul rate, and every SiLU and its
derivative is a pass through memory (``benchmarks/NOTES.md``, training
throughput). The kernel runs each network over tiles of 32 rows that stay in
L1, layer by layer with fused multiply-adds (AVX-512 or AVX2), keeps each hidden
layer's activation and sigmoid for the backward pass (streamed past the
caches), and sums the gradient per tile in registers, over fixed chunks of
512 rows, then the chunks pairwise, so the result does not depend on the
number of threads (bit for bit).

The numbers are the same function as brax's MLP (``x W + b`` per layer, SiLU
between, none after the last) to float32 rounding, not bit for bit: the
sums run in another order and the sigmoid's ``exp`` is the kernel's own (about
1 ulp); tested against brax's MLP and against a float64 backward by hand.
Training with it is therefore another draw of the same recipe, so it is
opt-in (``PPOConfig.sgd_kernel``, ``jaxflock train --sgd-kernel``; with it the
entropy's normal draws are also made ahead of the minibatch loop, see
``ppo.entropy_given_noise``); the shipped models were trained without it.

A third call runs the forward alone (no residuals) for a trained policy's
inference: in the JAX environment's step when it runs the CPU step kernel
(``NetworkPolicy.with_kernel``, asked for by
:func:`jaxflock.task.policies.member_directions`), and in PPO's rollouts with
``sgd_kernel``. One network over many environments is one call over all their
rows (vmapped with ``expand_dims``: the parameters are not copied per
environment); each row's numbers do not depend on how many rows there are.

Used where it applies: float32, one CPU device (XLA cannot split a custom
call over a mesh), hidden widths that are multiples of 16 (up to 256);
anywhere else, and without a C++ compiler, the networks are brax's.
"""

from __future__ import annotations

import functools
import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from ..runtime import quiet_mujoco_import

quiet_mujoco_import()  # before brax's import below

from brax.training.acme import running_statistics  # noqa: E402

from . import build as native  # noqa: E402

FORWARD = "jaxflock_mlp_forward"
INFER = "jaxflock_mlp_infer"
BACKWARD = "jaxflock_mlp_backward"
SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "mlp_kernel.cc")
FLAGS = native.COMMON_FLAGS + ("-ffp-contract=fast",)  # fused multiply-adds in the products
WHAT = "CPU SGD kernel"
MAX_WIDTH = 256


def available() -> bool:
    """Whether the kernel is built and registered (once per process)."""
    return native.load(
        SOURCE,
        FLAGS,
        ((FORWARD, "JaxflockMlpForward"), (INFER, "JaxflockMlpInfer"), (BACKWARD, "JaxflockMlpBackward")),
        WHAT,
        "brax's networks",
    )


#: brax's Gaussian policy with one learned log standard deviation per action
#: (``PolicyModuleWithStd``, ``noise_std_type="log"``): an MLP activated after its
#: last hidden layer, then a linear mean layer, then the std outside the MLP.
_GAUSSIAN = {"MLP_0", "Dense_0", "std_logparam"}


def _layers(params) -> list:
    """The dense layers, in order, of a brax MLP's parameters ``{'params':
    {'hidden_0': {'kernel', 'bias'}, ...}}`` or of the Gaussian policy's (its
    MLP's hidden layers, then the mean layer): the kernel's one function,
    SiLU between the layers, none after the last."""
    layers = params["params"]
    if set(layers) == _GAUSSIAN:
        hidden = layers["MLP_0"]
        return [hidden[f"hidden_{i}"] for i in range(len(hidden))] + [layers["Dense_0"]]
    return [layers[f"hidden_{i}"] for i in range(len(layers))]


def _known(params) -> bool:
    layers = params.get("params") if isinstance(params, dict) else None
    if not isinstance(layers, dict) or not layers:
        return False
    if set(layers) == _GAUSSIAN:
        hidden = layers["MLP_0"]
        return set(layers["std_logparam"]) == {"log_value"} and set(hidden) == {
            f"hidden_{i}" for i in range(len(hidden))
        }
    return set(layers) == {f"hidden_{i}" for i in range(len(layers))}


def layer_widths(params) -> tuple[int, ...]:
    """The widths (input, hidden..., output) of the network's dense layers (:func:`_layers`)."""
    kernels = [layer["kernel"] for layer in _layers(params)]
    return (kernels[0].shape[-2],) + tuple(k.shape[-1] for k in kernels)


def fits(widths: tuple[int, ...]) -> bool:
    """Whether the kernel handles a network of these widths."""
    hidden = widths[1:-1]
    return all(w % 16 == 0 and w <= MAX_WIDTH for w in hidden) and widths[0] <= MAX_WIDTH and widths[-1] <= MAX_WIDTH


def applies(params, x) -> bool:
    """Whether the kernel can stand in for brax's MLP here."""
    return (
        x.dtype == jnp.float32
        and _known(params)
        and fits(layer_widths(params))
        and native.one_device(WHAT, "brax's networks")
        and available()
    )


def _flatten(params) -> jax.Array:
    parts = []
    for layer in _layers(params):
        parts += [layer["kernel"].reshape(-1), layer["bias"]]
    return jnp.concatenate(parts)


def _residual_width(widths: tuple[int, ...]) -> int:
    return 2 * sum(widths[1:-1])


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _mlp_rows(flat: jax.Array, x: jax.Array, widths: tuple[int, ...]) -> jax.Array:
    return _forward(flat, x, widths)[0]


def _forward(flat, x, widths):
    rows = x.shape[0]
    out = (
        jax.ShapeDtypeStruct((rows, widths[-1]), jnp.float32),
        jax.ShapeDtypeStruct((rows, _residual_width(widths)), jnp.float32),
    )
    return jax.ffi.ffi_call(FORWARD, out, vmap_method="broadcast_all")(x, flat, dims=np.asarray(widths, np.int64))


def _mlp_rows_fwd(flat, x, widths):
    y, residuals = _forward(flat, x, widths)
    return y, (flat, x, residuals)


def _mlp_rows_bwd(widths, saved, dy):
    flat, x, residuals = saved
    out = jax.ShapeDtypeStruct(flat.shape, jnp.float32)
    grad = jax.ffi.ffi_call(BACKWARD, out, vmap_method="broadcast_all")(
        x, flat, residuals, dy, dims=np.asarray(widths, np.int64)
    )
    # x enters only through stop_gradient (see mlp): its cotangent is zero by construction
    return grad, jnp.zeros_like(x)


_mlp_rows.defvjp(_mlp_rows_fwd, _mlp_rows_bwd)


def _as_rows(params, x: jax.Array):
    """(widths, x as [rows, d_in] held constant, the output's shape)."""
    widths = layer_widths(params)
    if x.shape[-1] != widths[0]:
        raise ValueError(f"the network takes {widths[0]} inputs, the observation has {x.shape[-1]}")
    lead = x.shape[:-1]
    return widths, jax.lax.stop_gradient(x).reshape(math.prod(lead), widths[0]), lead + (widths[-1],)


def mlp(params, x: jax.Array) -> jax.Array:
    """brax's MLP (SiLU hidden layers, linear output) of ``params`` at ``x``
    [..., d_in] -> [..., d_out], differentiable in ``params`` only: ``x`` is
    treated as a constant (in PPO it is the normalised observation)."""
    widths, rows, shape = _as_rows(params, x)
    return _mlp_rows(_flatten(params).astype(jnp.float32), rows, widths).reshape(shape)


def infer(params, x: jax.Array) -> jax.Array:
    """The forward pass alone (no residuals, not differentiable), for a policy's
    inference in the step: brax's MLP of ``params`` at ``x`` [..., d_in] -> [..., d_out].
    Each row's numbers are those of :func:`mlp`'s forward, bit for bit, whatever the
    number of rows."""
    widths, rows, shape = _as_rows(params, x)
    out = jax.ShapeDtypeStruct((rows.shape[0], widths[-1]), jnp.float32)
    flat = jax.lax.stop_gradient(_flatten(params).astype(jnp.float32))
    # expand_dims: under vmap over environments the one network is not copied per environment
    y = jax.ffi.ffi_call(INFER, out, vmap_method="expand_dims")(rows, flat, dims=np.asarray(widths, np.int64))
    return y.reshape(shape)


def apply(network, normalizer, params, obs: jax.Array, differentiable: bool = True) -> jax.Array:
    """brax's ``network.apply(normalizer, params, obs)`` (a policy or value
    network of ``make_networks``: normalise, then the MLP), by the kernel where it
    applies (:func:`mlp`, or :func:`infer` where no gradient is taken), by brax's
    network elsewhere; the output shaped as brax's (the value network's squeezed;
    the Gaussian policy's ``(mean, std)``, its std ``exp(log_std)`` in JAX)."""
    if not applies(params, obs):
        return network.apply(normalizer, params, obs)
    out = (mlp if differentiable else infer)(params, running_statistics.normalize(obs, normalizer))
    if set(params["params"]) == _GAUSSIAN:
        std = jnp.exp(params["params"]["std_logparam"]["log_value"])
        return out, jnp.broadcast_to(std, out.shape)
    return out.reshape(jax.eval_shape(network.apply, normalizer, params, obs).shape)
