"""The policy and value networks of every learning approach (brax's PPO
networks), and the map from the policy's tanh output to the approach's box."""

from __future__ import annotations

import functools
from typing import Any

import jax
from brax.training.acme import running_statistics
from brax.training.agents.ppo import networks as ppo_networks
from flax import struct

from .. import approaches


@functools.lru_cache(maxsize=None)
def make_networks(approach: str, policy_hidden: tuple[int, ...], value_hidden: tuple[int, ...]):
    """brax PPO networks for an approach's observation and action sizes
    (observations normalised by brax's running statistics)."""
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
