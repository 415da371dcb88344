"""A formation rule built from the five principles, and the hybrid approach
that learns a bounded correction on top of it (docs/formation.md).

Boids (SPEC 3.4) add the five principle vectors to a member's direction.
Two things keep boids' members from flying close *and* surviving: the
separation vector pushes at every neighbour within R = 5 (so a close flock
is pushed apart, and a spread flock meets obstacles outside the leader's
cleared corridor), and the leader-following vector points at the leader
(so members converge on the leader's wake and meet each other there).
The formation rule replaces both:

    d' = normalise(d_i + heading * ali / speed + pursuit * lead
                   + lateral * (lead - (lead . d_i) d_i) + avoidance * avo
                   + repulsion * sum_{j: r_ij < spacing} (spacing - r_ij) / r_ij * unit(p_i - p_j))

- ``d_i + ali / speed`` is the neighbours' mean direction (ali is their mean
  velocity less the member's own), so with ``heading = 1`` a member copies
  its neighbours' heading: a flock flying one heading keeps its shape;
- the leader offset across the member's own direction closes the gap
  sideways, which costs no ground; ``pursuit`` is a weak pull along the
  whole offset so that a member heading away from the leader turns back;
- repulsion acts only on the (at most 10) nearest neighbours inside
  ``spacing``: a short-range push, not boids' long-range one.

Everything in it is what a member already senses in SPEC 3 (its principle
vectors and its nearest neighbours within R); the leader's heading is not
used. Its avoidance term is the unit vector away from the *obstacles* within
R, whatever the rule set's avoidance vector steers from: the rule keeps its
neighbours apart with its own short-range repulsion, and under SPEC 3.3 as
amended (drones in the avoidance vector) the rule with the rule set's vector
kept 22.3 of 30 at a leader distance of 26.5 (docs/formation.md), because a
flock flying close pushes every member outwards at full weight. This module holds the maths: :class:`Formation` (the six gains) and
:func:`formation_directions`. The values built on it live where their kind
lives: the ``formation`` and ``hybrid`` approaches and
:func:`~jaxflock.task.approaches.hybrid_approach` (whose network adds
``residual * action``, action in [-1, 1]^3, to the rule's direction) in
:mod:`jaxflock.task.approaches`, and
:class:`~jaxflock.task.policies.FormationPolicy` (the rule with fixed gains, a
baseline like boids) in :mod:`jaxflock.task.policies`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import jax
import jax.numpy as jnp

from ..sim import neighbours
from ..sim.dynamics import EnvParams, SwarmState
from ..sim.perception import sense, unit_or
from ..sim.principles import ALIGNMENT, AVOIDANCE, LEADER, avoidance
from .nearest import nearest_features

#: The gains, in the order of a formation action's columns.
GAIN_NAMES = ("heading", "pursuit", "lateral", "avoidance", "spacing", "repulsion")


@dataclasses.dataclass(frozen=True)
class Formation:
    """The gains of the formation rule (module docstring).

    Attributes:
      heading: weight of the neighbours' mean direction (1: copy it).
      pursuit: per unit of leader offset, along the whole offset.
      lateral: per unit of leader offset across the member's direction.
      avoidance: weight of the unit vector away from the obstacles within R
        (SPEC 3.3's, over obstacles only).
      spacing: radius (units) inside which neighbours repel.
      repulsion: weight of the short-range push.

    The defaults were set in exploratory probes and then checked one gain at
    a time on the validation suite (``docs/formation.md``).
    """

    heading: float = 1.0
    pursuit: float = 0.03
    lateral: float = 0.05
    avoidance: float = 0.6
    spacing: float = 1.0
    repulsion: float = 1.0

    def __post_init__(self):
        for name in GAIN_NAMES:
            v = getattr(self, name)
            if not is_number(v) or not math.isfinite(v) or not 0 <= v <= 1e6:
                raise ValueError(f"formation gain {name} must be a finite number in [0, 1e6], got {v!r}")
            object.__setattr__(self, name, float(v) + 0.0)  # + 0.0: no -0.0

    def as_array(self) -> jax.Array:
        return jnp.asarray([getattr(self, n) for n in GAIN_NAMES])

    @classmethod
    def parse(cls, text: str) -> "Formation":
        """``"name=value,..."`` over the defaults."""
        values = {}
        parts = [p.strip() for p in str(text).split(",")]
        if not any(parts):
            raise ValueError("no formation gains given: name=value,... (or no colon for the defaults)")
        for part in parts:
            if not part:
                raise ValueError(f"empty formation gain in {text!r}: name=value separated by commas")
            name, eq, value = part.partition("=")
            name = name.strip()
            if not eq or name not in GAIN_NAMES:
                raise ValueError(f"formation gain {part!r}: use name=value with a name from {', '.join(GAIN_NAMES)}")
            if name in values:
                raise ValueError(f"formation gain {name} given twice in {text!r}")
            try:
                values[name] = float(value)
            except ValueError:
                raise ValueError(f"formation gain {name}={value!r} is not a number") from None
        return cls(**values)


def formation_directions(params: EnvParams, state: SwarmState, gains: jax.Array) -> jax.Array:
    """The formation rule's unit directions [N, 3] from one swarm's state.

    Args:
      gains: [6] for every member, or [N, 6] per drone, in ``GAIN_NAMES``
        order (checked values come from :class:`Formation`).
    """
    dt = state.dir.dtype
    gains = jnp.asarray(gains, dt)
    n, k = state.pos.shape[0], len(GAIN_NAMES)
    if gains.shape not in ((k,), (n, k)):
        raise ValueError(
            f"formation gains must have shape ({k},) or ({n}, {k}) ({', '.join(GAIN_NAMES)}), got {gains.shape}"
        )
    g = jnp.broadcast_to(gains, (n, k))
    heading, pursuit, lateral, avoid, spacing, repulse = (g[:, j : j + 1] for j in range(k))
    d = state.dir
    p = state.principles
    lead = p[:, LEADER]
    across = lead - jnp.sum(lead * d, axis=1, keepdims=True) * d
    avo = obstacle_avoidance(params, state)
    u = heading * p[:, ALIGNMENT] / params.speed + pursuit * lead + lateral * across + avoid * avo
    return unit_or(d + u + repulse * _short_push(params, state, spacing), d)


def obstacle_avoidance(params: EnvParams, state: SwarmState) -> jax.Array:
    """[N, 3] the unit vector away from the obstacles within R (SPEC 3.3 over
    obstacles only), 0 for the leader and removed drones. Under a rule set
    whose avoidance is obstacles only it is the state's own vector (so the
    rule's earlier results reproduce bit for bit); otherwise it is sensed
    again from the positions."""
    if params.rules.avoidance == "obstacles":
        return state.principles[:, AVOIDANCE]
    sur = sense(state.pos, params.grid, params.centres, params.radii)
    avo = avoidance(sur, params.perception_radius)
    return jnp.where(neighbours.alive_members(state.alive)[:, None], avo, 0.0)


def _short_push(params: EnvParams, state: SwarmState, spacing: jax.Array) -> jax.Array:
    """[N, 3] sum over the nearest neighbours inside ``spacing`` ([N, 1]) of
    ``(spacing - r) / r`` times the unit vector away from each."""
    drones, _ = nearest_features(params, state)
    r, towards = drones[..., 0], drones[..., 1:]
    inside = (r > 0) & (r < spacing)
    push = jnp.where(inside, (spacing - r) / jnp.where(inside, r, 1.0), 0.0)
    return -jnp.sum(towards * push[..., None], axis=1)


def check_formation(formation) -> "Formation":
    """``formation`` itself, or the defaults for None; anything else is refused."""
    if formation is None:
        return Formation()
    if not isinstance(formation, Formation):
        raise ValueError(f"formation must be a Formation (or None for the defaults), got {formation!r}")
    return formation


def is_number(v) -> bool:
    """A real number that is not a bool (numpy and JAX scalars included)."""
    return isinstance(v, numbers.Real) and not isinstance(v, (bool, jnp.bool_))
