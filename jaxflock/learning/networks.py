"""The policy and value networks of the learning approaches, as values, and
the map from the policy's tanh output to an approach's action box.

A **network factory** is brax's ``network_factory(observation_size,
action_size, preprocess_observations_fn=...) -> PPONetworks`` (for example
``functools.partial(brax.training.agents.ppo.networks.make_ppo_networks,
policy_hidden_layer_sizes=(128, 128))``). jaxflock's default is
:class:`MLPNetworks`, a frozen value (hidden sizes, activation, policy
parametrisation), so networks are cached by what they are, never by an
approach's name: two factories that are equal build one set of networks, a
changed one builds new ones.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics, specs
from brax.training.agents.ppo import networks as ppo_networks
from flax import linen, struct

from .. import checks
from ..task import approaches

#: How a run records an :class:`MLPNetworks` of another activation
#: (``"mlp:relu"``); the sizes are the run's two hidden-size fields.
MLP_RECORD = "mlp"

#: Activations an :class:`MLPNetworks` may name (None: brax's default, SiLU).
ACTIVATIONS = {"silu": None, "relu": linen.relu, "tanh": linen.tanh, "elu": linen.elu}

#: How an :class:`MLPNetworks` policy turns its MLP into an action distribution
#: (docs/training.md, "The policy's parametrisation"). ``gaussian``: a Gaussian
#: whose mean is the MLP's output and whose log standard deviation is one learned
#: parameter per action (0 at the start), orthogonal weights (gain sqrt 2, 0.01 on
#: the mean's layer: the policy starts near the box's centre); actions outside the
#: box are clipped by the approach's steer (Stable-Baselines3's policy, the default
#: since 2026-12-22). ``tanh``: brax's tanh-squashed Gaussian, the MLP giving mean
#: and a softplus scale per action, LeCun-uniform weights (every run before).
PARAMETRISATIONS = ("gaussian", "tanh")


def layer_sizes(name: str, value) -> tuple[int, ...]:
    """``value`` as a tuple of hidden-layer widths, or a ValueError naming ``name``."""
    return checks.sizes(name, value)


@dataclasses.dataclass(frozen=True)
class MLPNetworks:
    """brax's PPO networks: a policy MLP and a value MLP, observations
    normalised by brax's running statistics.

    Attributes:
      policy_hidden, value_hidden: hidden layer widths.
      activation: a key of :data:`ACTIVATIONS`.
      parametrisation: the policy's distribution, one of :data:`PARAMETRISATIONS`
        (``gaussian``, the default; ``tanh``, brax's, every run before 2026-12-22).
      initial_std: the Gaussian's standard deviation at the start, in the action's
        units before clipping (1.0, Stable-Baselines3's; its log is the learned
        parameter). The tanh policy's scale comes from its MLP: it takes only 1.0.
    """

    policy_hidden: tuple[int, ...] = (64, 64)
    value_hidden: tuple[int, ...] = (64, 64)
    activation: str = "silu"
    parametrisation: str = "gaussian"
    initial_std: float = 1.0

    def __post_init__(self):
        for what in ("policy_hidden", "value_hidden"):
            object.__setattr__(self, what, layer_sizes(what, getattr(self, what)))
        if not isinstance(self.activation, str) or self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}: use one of {', '.join(ACTIVATIONS)}")
        if not isinstance(self.parametrisation, str) or self.parametrisation not in PARAMETRISATIONS:
            raise ValueError(
                f"unknown policy parametrisation {self.parametrisation!r}: use one of {', '.join(PARAMETRISATIONS)}"
            )
        std = self.initial_std
        if isinstance(std, bool) or not isinstance(std, (int, float)) or not math.isfinite(std) or std <= 0:
            raise ValueError(f"initial_std must be a positive finite number, got {std!r}")
        object.__setattr__(self, "initial_std", float(std))
        if self.parametrisation == "tanh" and self.initial_std != 1.0:
            raise ValueError(
                f"initial_std={std!r} needs parametrisation='gaussian' (the tanh policy's scale comes from its MLP)"
            )

    @property
    def name(self) -> str:
        return "mlp"

    @property
    def record(self) -> str:
        """How a run records it (the sizes are the run's two hidden-size
        fields): ``mlp:silu`` for brax's tanh policy, as every earlier record
        means, ``mlp:silu:gaussian`` for the Gaussian one, ``mlp:silu:gaussian:std=0.5``
        for a Gaussian starting at another standard deviation."""
        suffix = "" if self.parametrisation == "tanh" else f":{self.parametrisation}"
        if self.initial_std != 1.0:
            suffix += f":std={self.initial_std!r}"
        return f"{MLP_RECORD}:{self.activation}{suffix}"

    def __call__(
        self, observation_size: int, action_size: int, preprocess_observations_fn=running_statistics.normalize
    ):
        extra = {} if ACTIVATIONS[self.activation] is None else {"activation": ACTIVATIONS[self.activation]}
        if self.parametrisation == "gaussian":
            orthogonal = jax.nn.initializers.orthogonal
            extra.update(
                distribution_type="normal",
                noise_std_type="log",
                init_noise_std=self.initial_std,
                policy_network_kernel_init_fn=orthogonal,
                policy_network_kernel_init_kwargs={"scale": math.sqrt(2.0)},
                value_network_kernel_init_fn=orthogonal,
                value_network_kernel_init_kwargs={"scale": math.sqrt(2.0)},
                mean_kernel_init_fn=orthogonal,
                mean_kernel_init_kwargs={"scale": 0.01},
            )
        return ppo_networks.make_ppo_networks(
            observation_size,
            action_size,
            preprocess_observations_fn=preprocess_observations_fn,
            policy_hidden_layer_sizes=self.policy_hidden,
            value_hidden_layer_sizes=self.value_hidden,
            **extra,
        )


def _build(factory: Callable, obs_size: int, action_size: int):
    try:
        hash(factory)
    except TypeError:  # a factory that is not hashable (a plain dataclass): built each time, not cached
        return _build_now(factory, obs_size, action_size)
    return _build_cached(factory, obs_size, action_size)


@functools.lru_cache(maxsize=None)
def _build_cached(factory: Callable, obs_size: int, action_size: int):
    return _build_now(factory, obs_size, action_size)


def _build_now(factory: Callable, obs_size: int, action_size: int):
    # eagerly, even when first asked for inside a jit trace: brax's networks keep a
    # dummy input array, which a trace would leave in the cache as a leaked tracer
    what = f"network factory {getattr(factory, '__name__', type(factory).__name__)!r}"
    try:
        with jax.ensure_compile_time_eval():
            nets = factory(obs_size, action_size, preprocess_observations_fn=running_statistics.normalize)
    except Exception as err:  # a user's factory may raise anything: name it, keep the first line
        first = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise ValueError(
            f"{what} failed when called as factory(observation_size={obs_size}, action_size={action_size}, "
            f"preprocess_observations_fn=...): {type(err).__name__}: {first}"[:400]
        ) from None
    check_networks(factory, nets, obs_size, action_size)
    return nets


def check_networks(factory, nets, obs_size: int, action_size: int) -> None:
    """What ``factory(obs_size, action_size, ...)`` returned is brax's
    ``PPONetworks``, whose networks apply to [B, obs_size] observations: a
    policy output of the distribution's parameter size, a value per row
    (checked on shapes, ``jax.eval_shape``). One ValueError naming the factory."""
    what = f"network factory {getattr(factory, '__name__', type(factory).__name__)!r}"
    parts = ("policy_network", "value_network", "parametric_action_distribution")
    if not all(hasattr(nets, p) for p in parts):
        raise ValueError(f"{what} must return brax's PPONetworks ({', '.join(parts)}), got {type(nets).__name__}")
    normalizer = running_statistics.init_state(specs.Array((obs_size,), jnp.float32))
    obs = jax.ShapeDtypeStruct((2, obs_size), jnp.float32)
    key = jax.random.PRNGKey(0)
    try:
        policy = jax.eval_shape(
            nets.policy_network.apply, normalizer, jax.eval_shape(nets.policy_network.init, key), obs
        )
        value = jax.eval_shape(nets.value_network.apply, normalizer, jax.eval_shape(nets.value_network.init, key), obs)
    except Exception as err:  # a user's networks may raise anything: name them
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{what}: its networks fail on observations [B, {obs_size}]: {first}") from None
    dist = nets.parametric_action_distribution
    size = dist.param_size
    if isinstance(policy, jax.ShapeDtypeStruct) and policy.shape != (2, size):
        raise ValueError(
            f"{what}: its policy network must output [B, {size}] (the distribution's parameters for "
            f"{action_size} actions), got {list(policy.shape)} for B = 2"
        )
    try:
        action = jax.eval_shape(dist.sample_no_postprocessing, policy, key)
    except Exception as err:  # a distribution that does not take the policy's output
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"{what}: its distribution cannot sample from its policy's output: {first}") from None
    if not isinstance(action, jax.ShapeDtypeStruct) or action.shape != (2, action_size):
        got = list(action.shape) if isinstance(action, jax.ShapeDtypeStruct) else type(action).__name__
        raise ValueError(
            f"{what}: its policy must draw [B, {action_size}] actions (the approach's action size), got {got} for B = 2"
        )
    if isinstance(value, jax.ShapeDtypeStruct) and value.shape != (2,):
        raise ValueError(f"{what}: its value network must output [B], got {list(value.shape)} for B = 2")


def make_networks(
    approach, factory: Callable | tuple[int, ...] = MLPNetworks(), value_hidden: tuple[int, ...] | None = None
):
    """brax PPO networks for an approach's observation and action sizes.

    Args:
      approach: an :class:`~jaxflock.task.approaches.Approach` (or a registered name).
      factory: a network factory (default :class:`MLPNetworks`); for the old
        call ``make_networks(approach, policy_hidden, value_hidden)`` the two
        size tuples.
    """
    if value_hidden is not None:
        factory = MLPNetworks(tuple(factory), tuple(value_hidden))
    spec = approaches.get(approach)
    return _build(factory, spec.obs_size, spec.action_size)


def to_action_box(approach, u: jax.Array) -> jax.Array:
    """Map tanh outputs in [-1, 1] to the approach's action box."""
    spec = approaches.get(approach)
    lo, hi = spec.action_low, spec.action_high
    return lo + (u + 1.0) * 0.5 * (hi - lo)


def kernel_fits(factory: Callable) -> bool:
    """Whether networks of ``factory`` are the kind the SGD kernel computes
    (brax's MLP with SiLU between layers, under either parametrisation: the
    Gaussian's log standard deviation is outside the MLP, in JAX)."""
    return isinstance(factory, MLPNetworks) and factory.activation == "silu"


def recorded_mlp(recorded, policy_hidden, value_hidden) -> MLPNetworks | None:
    """The :class:`MLPNetworks` a run's record names, or None for a user's
    factory. None recorded: brax's tanh policy with SiLU (what every run
    recorded without the field ran); ``mlp:ACT`` the tanh policy with ACT,
    ``mlp:ACT:gaussian`` the Gaussian one, ``mlp:ACT:gaussian:std=S`` one starting
    at standard deviation S (:attr:`MLPNetworks.record`)."""
    policy_hidden = layer_sizes("policy_hidden_layer_sizes", policy_hidden)
    value_hidden = layer_sizes("value_hidden_layer_sizes", value_hidden)
    if recorded is None:
        return MLPNetworks(tuple(policy_hidden), tuple(value_hidden), "silu", "tanh")
    parts = str(recorded).split(":")
    kind, activation, parametrisation = (parts + ["", ""])[:3]
    extra = parts[3:]
    parametrisation = parametrisation or "tanh"
    if kind != MLP_RECORD or activation not in ACTIVATIONS or parametrisation not in PARAMETRISATIONS:
        return None
    if len(extra) > 1 or (extra and not extra[0].startswith("std=")):
        return None
    try:
        std = float(extra[0][len("std=") :]) if extra else 1.0
        return MLPNetworks(tuple(policy_hidden), tuple(value_hidden), activation, parametrisation, std)
    except ValueError:
        return None


def factory_name(factory: Callable) -> str:
    """How a run records a network factory other than :class:`MLPNetworks`."""
    name = getattr(factory, "name", None) or getattr(factory, "__name__", None)
    if isinstance(factory, functools.partial):
        name = name or getattr(factory.func, "__name__", None)
    if not isinstance(name, str) or not name or name == "<lambda>":
        raise ValueError(
            f"a network factory needs a name to be recorded (a def, or a 'name' attribute), got {factory!r}"
        )
    if name == MLP_RECORD or name.startswith(MLP_RECORD + ":"):
        # the record would read back as an MLPNetworks, not as this factory
        raise ValueError(f"network factory name {name!r} is the form of MLPNetworks' records: give yours another")
    return name


@struct.dataclass
class NetworkParams:
    policy: Any
    value: Any
