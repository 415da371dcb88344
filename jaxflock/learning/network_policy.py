"""A trained network as a policy object, usable in both simulators."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from .networks import make_networks, to_action_box


@struct.dataclass
class NetworkPolicy:
    """A brax PPO policy network with its observation normaliser.

    ``act(obs, key)`` returns actions in the approach's box: the mode of the
    tanh-Gaussian when ``deterministic`` (the default, for evaluation), a
    sample otherwise.
    """

    normalizer: Any
    policy_params: Any
    approach: str = struct.field(pytree_node=False)
    policy_hidden: tuple = struct.field(pytree_node=False, default=(64, 64))
    value_hidden: tuple = struct.field(pytree_node=False, default=(64, 64))
    deterministic: bool = struct.field(pytree_node=False, default=True)

    def act(self, obs: jax.Array, key: jax.Array) -> jax.Array:
        nets = make_networks(self.approach, tuple(self.policy_hidden), tuple(self.value_hidden))
        dist = nets.parametric_action_distribution
        logits = nets.policy_network.apply(self.normalizer, self.policy_params, obs)
        if self.deterministic:
            u = dist.mode(logits)
        else:
            u = dist.postprocess(dist.sample_no_postprocessing(logits, key))
        return to_action_box(self.approach, jnp.asarray(u))
