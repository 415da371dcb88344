"""The nearest drones and obstacles of each member, as movement vector I
sees them (SPEC 5) and as the formation rule's short-range push uses them.

The JAX code is the reference; the CPU step kernel computes the same values
behind the one hook (:func:`jaxflock.native.kernels.nearest_features`).
"""

from __future__ import annotations

import jax.numpy as jnp

from ..native import kernels
from ..sim import neighbours
from ..sim.dynamics import EnvParams, SwarmState
from ..sim.perception import pair_mask, sense

N_NEIGHBOURS, N_OBSTACLES = 10, 5


def nearest_features(params: EnvParams, state: SwarmState):
    """(distance, unit direction) of the 10 nearest drones and 5 nearest
    obstacle centres within R of each drone, nearest first, zero-padded.

    Returns:
      drones [N, 10, 4] and obstacles [N, 5, 4].
    """
    return kernels.nearest_features(
        params, state, N_NEIGHBOURS, N_OBSTACLES, reference=lambda: nearest_features_reference(params, state)
    )


def nearest_features_reference(params: EnvParams, state: SwarmState):
    """:func:`nearest_features` in JAX (any device, dtype and neighbour mode)."""
    sur = sense(state.pos, params.grid, params.centres, params.radii, state.neighbours)
    r = params.perception_radius

    def pack(d2, offsets, mask, k):
        index, valid = neighbours.nearest(d2, mask, k)
        d2_k = jnp.take_along_axis(d2, index, axis=1)
        off = jnp.take_along_axis(offsets, index[..., None], axis=1)
        dist = jnp.sqrt(jnp.where(valid, d2_k, 1.0))
        unit = off / dist[..., None]
        feat = jnp.concatenate([dist[..., None], unit], axis=-1)
        return jnp.where(valid[..., None], feat, 0.0)

    nb_mask = neighbours.within(sur.d2, pair_mask(sur, state.alive), r)
    drones = pack(sur.d2, sur.diff, nb_mask, N_NEIGHBOURS)
    ob_mask = sur.obst_valid & (sur.obst_d2 < r * r) & (sur.obst_d2 > 0)
    obstacles = pack(sur.obst_d2, -sur.obst_rel, ob_mask, N_OBSTACLES)
    return drones, obstacles
