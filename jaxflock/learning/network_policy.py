"""A trained network as a policy object, usable in both simulators."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from . import mlp_kernel
from .networks import make_networks, to_action_box


@struct.dataclass
class NetworkPolicy:
    """A brax PPO policy network with its observation normaliser.

    ``act(obs, key)`` returns actions in the approach's box: the mode of the
    tanh-Gaussian when ``deterministic`` (the default, for evaluation), a
    sample otherwise. With ``kernel`` the network runs by the CPU kernel's
    inference call where it applies (:func:`mlp_kernel.infer`; the JAX
    environment asks for it with its step kernel, see
    :func:`jaxflock.policies.member_directions`): the same function to float32
    rounding, not bit for bit.
    """

    normalizer: Any
    policy_params: Any
    approach: str = struct.field(pytree_node=False)
    policy_hidden: tuple = struct.field(pytree_node=False, default=(64, 64))
    value_hidden: tuple = struct.field(pytree_node=False, default=(64, 64))
    deterministic: bool = struct.field(pytree_node=False, default=True)
    kernel: bool = struct.field(pytree_node=False, default=False)

    def with_kernel(self) -> "NetworkPolicy":
        """This policy with its network by the CPU kernel where it applies."""
        return self.replace(kernel=True)

    def logits(self, obs: jax.Array) -> jax.Array:
        network = make_networks(self.approach, tuple(self.policy_hidden), tuple(self.value_hidden)).policy_network
        if self.kernel:
            return mlp_kernel.apply(network, self.normalizer, self.policy_params, obs, differentiable=False)
        return network.apply(self.normalizer, self.policy_params, obs)

    def act(self, obs: jax.Array, key: jax.Array) -> jax.Array:
        dist = make_networks(self.approach, tuple(self.policy_hidden),
                             tuple(self.value_hidden)).parametric_action_distribution
        logits = self.logits(obs)
        if self.deterministic:
            u = dist.mode(logits)
        else:
            u = dist.postprocess(dist.sample_no_postprocessing(logits, key))
        return to_action_box(self.approach, jnp.asarray(u))
