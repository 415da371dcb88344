"""A trained network as a policy object, usable in both simulators."""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from ..native import kernels
from ..task import approaches
from .networks import MLPNetworks, kernel_fits, make_networks, to_action_box


@struct.dataclass
class NetworkPolicy:
    """A brax PPO policy network with its observation normaliser.

    ``act(obs, key)`` returns actions in the approach's box: the mode of the
    policy's distribution when ``deterministic`` (the default, for evaluation:
    the Gaussian's mean, or the tanh-Gaussian's squashed mean), a sample
    otherwise (a Gaussian's action outside the box is clipped by the
    approach's steer). With ``kernel`` the network runs by the CPU kernel's
    inference call where it applies (:mod:`jaxflock.native.kernels`; the JAX
    environment asks for it with its step kernel): the same function to
    float32 rounding, not bit for bit.

    Attributes:
      approach: the :class:`~jaxflock.task.approaches.Approach` it steers (a
        registered name is taken too and stored as its value).
      network: the network factory that built it (default
        :class:`~jaxflock.learning.networks.MLPNetworks` of
        ``policy_hidden`` and ``value_hidden``).
    """

    normalizer: Any
    policy_params: Any
    approach: approaches.Approach = struct.field(pytree_node=False)
    policy_hidden: tuple = struct.field(pytree_node=False, default=(64, 64))
    value_hidden: tuple = struct.field(pytree_node=False, default=(64, 64))
    deterministic: bool = struct.field(pytree_node=False, default=True)
    kernel: bool = struct.field(pytree_node=False, default=False)
    network: Callable | None = struct.field(pytree_node=False, default=None)

    def __post_init__(self):
        object.__setattr__(self, "approach", approaches.get(self.approach))
        if self.network is None:
            object.__setattr__(self, "network", MLPNetworks(tuple(self.policy_hidden), tuple(self.value_hidden)))

    def with_kernel(self) -> "NetworkPolicy":
        """This policy with its network by the CPU kernel where it applies."""
        return self.replace(kernel=True)

    def _networks(self):
        return make_networks(self.approach, self.network)

    def logits(self, obs: jax.Array) -> jax.Array:
        network = self._networks().policy_network
        return kernels.network_apply(
            network,
            self.normalizer,
            self.policy_params,
            obs,
            enabled=self.kernel and kernel_fits(self.network),
            differentiable=False,
        )

    def act(self, obs: jax.Array, key: jax.Array) -> jax.Array:
        dist = self._networks().parametric_action_distribution
        logits = self.logits(obs)
        if self.deterministic:
            u = dist.mode(logits)
        else:
            u = dist.postprocess(dist.sample_no_postprocessing(logits, key))
        return to_action_box(self.approach, jnp.asarray(u))
