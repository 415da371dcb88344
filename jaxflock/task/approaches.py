"""How members are steered (SPEC 4 and 5): each approach's observation and how
its action becomes a new direction.

An :class:`Approach` is a value: it pairs ``observe(params, state) -> obs``
with ``steer(params, state, action) -> [N, 3] directions`` (and, optionally,
an episode-end rule of its own). The environment, the trainer, the evaluator
and the PyBullet replay all take the value; names are only the command line's
handles, through one registry (:func:`register_approach`, :func:`get`).
Observation layouts are declared once, as :class:`Feature` lists, and
:func:`layout_table` renders them for the docs, so code and documentation
cannot drift apart.

Per-drone approaches give an observation row per drone ([N, obs]); rows of the
leader and of removed drones are zero and are masked by the learner. The
centralised approach gives one row for the whole swarm ([1, obs]).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..sim import neighbours
from ..sim.dynamics import SwarmState, heading, mean_leader_distance
from ..sim.perception import safe_norm, unit_or
from ..sim.principles import AVOIDANCE, COHESION, LEADER, SEPARATION
from . import formation
from .approach import MAX_ACTION_SIZE, Approach, Feature  # noqa: F401 (re-exported: the values' home)
from .nearest import N_NEIGHBOURS, N_OBSTACLES, nearest_features, nearest_features_reference  # noqa: F401

WEIGHT_LOW, WEIGHT_HIGH = 1e-4, 1.0


def layout_table(approach: Approach) -> str:
    """Markdown table (name, slice, meaning, units) of an observation layout."""
    rows = ["| name | slice | meaning | units |", "|---|---|---|---|"]
    for f in approach.features:
        s = approach.slices()[f.name]
        meaning = f.meaning.replace("|", "\\|")  # a literal pipe would split the markdown cell
        rows.append(f"| `{f.name}` | `{s.start}:{s.stop}` | {meaning} | {f.units} |")
    return "\n".join(rows)


def observation_tables() -> str:
    """All observation layouts as markdown (what docs/observations.md holds)."""
    parts = []
    for spec in (APPROACHES[name] for name in SHIPPED):
        if not spec.features:
            continue
        per = "per member" if spec.per_drone else "one per swarm"
        parts.append(
            f"### `{spec.name}`: {spec.description}\n\nobservation {spec.obs_size} values ({per}); "
            f"action {spec.action_size} values in [{spec.action_low:g}, {spec.action_high:g}]\n\n" + layout_table(spec)
        )
    return "\n\n".join(parts) + "\n"


# ----------------------------------------------------------------- steering
def weighted_directions(state: SwarmState, weights: jax.Array) -> jax.Array:
    """Boids rule (SPEC 3.4): ``normalise(d + sum_k w_k * principle_k)``.

    Args:
      weights: [5] for every member, or [N, 5] per drone, in the order
        alignment, cohesion, separation, leader-following, avoidance.
    """
    w = jnp.broadcast_to(jnp.asarray(weights, state.dir.dtype), state.pos.shape[:1] + (5,))
    u = jnp.sum(w[:, :, None] * state.principles, axis=1)
    return unit_or(state.dir + u, state.dir)


def _steer_boids(params, state, action):
    return weighted_directions(state, action)


def _steer_weights(params, state, action):
    return weighted_directions(state, jnp.clip(action, WEIGHT_LOW, WEIGHT_HIGH))


def _steer_central(params, state, action):
    return weighted_directions(state, _central_weights(action))


def _steer_vector(params, state, action):
    a = jnp.clip(action, -1.0, 1.0).astype(state.dir.dtype)
    return unit_or(a, state.dir)


def angles_of(direction: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Yaw and pitch of unit directions [..., 3] (inverse of ``heading``)."""
    yaw = jnp.arctan2(direction[..., 1], direction[..., 0])
    pitch = jnp.arctan2(direction[..., 2], jnp.hypot(direction[..., 0], direction[..., 1]))
    return yaw, pitch


def _steer_yawpitch(params, state, action):
    a = jnp.clip(action, -1.0, 1.0).astype(state.dir.dtype)
    yaw, pitch = angles_of(state.dir)
    return heading(yaw + a[:, 0] * params.turn_rate, pitch + a[:, 1] * params.turn_rate)


def _central_weights(action):
    return jnp.clip(jnp.reshape(action, (-1, 5))[0], WEIGHT_LOW, WEIGHT_HIGH)


#: The shipped steers the sequential kernel knows: weights on the principle vectors
#: from the action, or directions that depend on nothing but the drone's own row.
_WEIGHTS_OF = {
    _steer_boids: lambda action: action,
    _steer_weights: lambda action: jnp.clip(action, WEIGHT_LOW, WEIGHT_HIGH),
    _steer_central: _central_weights,
}
_ROW_LOCAL = (_steer_vector, _steer_yawpitch)


#: How far from 1 a steer's squared length may be and still count as a unit direction,
#: kept as it is (float32 unit vectors are within about 1e-7).
UNIT_TOLERANCE = 1e-6


def as_directions(raw: jax.Array, dir: jax.Array) -> jax.Array:
    """SPEC 3.4 on any steer's output [N, 3]: unit directions. A row of
    length below 1e-12, or not finite, keeps the drone's direction ``dir``
    (a member's state never holds NaN); a row that is a unit vector already
    is kept as it is, bit for bit; any other is normalised."""
    raw = jnp.asarray(raw).astype(dir.dtype)
    sq = jnp.sum(raw * raw, axis=-1, keepdims=True)
    finite = jnp.all(jnp.isfinite(raw), axis=-1, keepdims=True)
    ok = finite & (sq >= 1e-24)
    unit = jnp.abs(sq - 1.0) < UNIT_TOLERANCE
    norm = jnp.sqrt(jnp.where(ok, sq, 1.0))
    # a finite row whose square overflows (1e30 in float32) is scaled by its largest entry first;
    # every other row is divided by its own norm, as before, bit for bit
    big = finite & ~jnp.isfinite(sq)
    scale = jnp.where(big, jnp.max(jnp.abs(raw), axis=-1, keepdims=True), 1.0)
    scaled = raw / scale
    norm = jnp.where(big, jnp.sqrt(jnp.sum(scaled * scaled, axis=-1, keepdims=True)), norm)
    return jnp.where(ok, jnp.where(unit, raw, jnp.where(big, scaled, raw) / norm), dir)


class Steering:
    """``approach.steer(params, seen, action)`` as a function of the state a
    drone sees (what :func:`jaxflock.sim.update.advance` takes), with a
    kernel form for the shipped steers (:func:`kernel_form`), so the CPU
    sequential kernel can stand in for the JAX loop."""

    def __init__(self, approach: Approach, params, action: jax.Array):
        self.approach, self.params, self.action = approach, params, action

    def __call__(self, seen: SwarmState) -> jax.Array:
        return as_directions(self.approach.steer(self.params, seen, self.action), seen.dir)

    def kernel_form(self, state: SwarmState):
        """(weights [N, 5], None) for a weighted rule, (None, directions [N, 3])
        for a steer whose row i depends only on drone i's own direction (it
        does not change before drone i's turn, so the snapshot's serves), or
        None for any other steer (a user's, the formation rule's)."""
        steer = self.approach.steer
        if steer in _WEIGHTS_OF:
            w = jnp.asarray(_WEIGHTS_OF[steer](self.action), state.dir.dtype)
            return jnp.broadcast_to(w, state.pos.shape[:1] + (5,)), None
        if steer in _ROW_LOCAL:
            return None, self(state)
        return None


# -------------------------------------------------------------- observations
def _masked(state: SwarmState, obs: jax.Array) -> jax.Array:
    return jnp.where(neighbours.alive_members(state.alive)[:, None], obs, 0.0)


def _leader_offset(state: SwarmState):
    off = state.pos[0][None, :] - state.pos
    return off, safe_norm(off, keepdims=True)


def _obs_weights(params, state):
    _, dist = _leader_offset(state)
    return _masked(state, jnp.concatenate([dist, state.principles.reshape(-1, 15)], axis=1))


def _obs_vector2(params, state):
    _, dist = _leader_offset(state)
    p = state.principles
    return _masked(
        state, jnp.concatenate([dist, p[:, COHESION], p[:, SEPARATION], p[:, LEADER], p[:, AVOIDANCE]], axis=1)
    )


def _obs_yawpitch(params, state):
    return jnp.concatenate([_obs_vector2(params, state), _masked(state, state.dir)], axis=1)


def _obs_vector1(params, state):
    off, dist = _leader_offset(state)
    unit = jnp.where(dist > 0, off / jnp.where(dist > 0, dist, 1.0), 0.0)
    drones, obstacles = nearest_features(params, state)
    n = state.pos.shape[0]
    obs = jnp.concatenate([dist, unit, state.velocity(params), drones.reshape(n, -1), obstacles.reshape(n, -1)], axis=1)
    return _masked(state, obs)


def _obs_central(params, state):
    member = neighbours.alive_members(state.alive)
    mf = member.astype(state.pos.dtype)
    n_m = jnp.maximum(jnp.sum(mf), 1.0)
    _, dist = _leader_offset(state)
    mean = lambda x: jnp.sum(x * mf.reshape((-1,) + (1,) * (x.ndim - 1)), axis=0) / n_m  # noqa: E731
    near_obstacle = safe_norm(state.principles[:, AVOIDANCE]) > 0
    row = jnp.concatenate(
        [
            jnp.sum(mf)[None] / (state.pos.shape[0] - 1),
            mean(dist),
            mean(state.principles).reshape(-1),
            mean(near_obstacle.astype(state.pos.dtype)[:, None]),
        ]
    )
    return row[None, :]


def _vec(name: str, meaning: str, units: str) -> Feature:
    return Feature(name, 3, meaning, units)


_DIST_L = Feature("leader_distance", 1, "|p_L - p_i|", "units")
_PRINCIPLES = (
    _vec("alignment", "mean neighbour velocity minus own velocity", "units/step"),
    _vec("cohesion", "mean neighbour position minus own position", "units"),
    _vec("separation", "sum of (p_i - p_j) over neighbours", "units"),
    _vec("leader_following", "p_L - p_i", "units"),
    _vec(
        "obstacle_avoidance",
        "unit avoidance vector (SPEC 3.3: away from the rule set's bodies within R; 0 if none)",
        "1",
    ),
)


def _far_from_leader(params, state):
    """SPEC 5, movement vector II: the alive members' mean leader distance is above 50."""
    mean, _ = mean_leader_distance(state)
    return mean > 50.0


BOIDS, WEIGHTS, CENTRAL, VECTOR1, VECTOR2, YAWPITCH = (
    Approach(
        name="boids",
        description="fixed weights for all members (SPEC 4)",
        features=(),
        action_size=5,
        action_low=0.0,
        action_high=float("inf"),
        observe=lambda params, state: jnp.zeros((state.pos.shape[0], 0), state.pos.dtype),
        steer=_steer_boids,
    ),
    Approach(
        name="weights",
        description="decentralised: each member's policy picks its 5 weights",
        features=(_DIST_L,) + _PRINCIPLES,
        action_size=5,
        action_low=WEIGHT_LOW,
        action_high=WEIGHT_HIGH,
        observe=_obs_weights,
        steer=_steer_weights,
    ),
    Approach(
        name="central",
        description="centralised: one policy picks 5 weights for the whole swarm",
        features=(
            Feature("alive_fraction", 1, "members alive / (N - 1)", "1"),
            Feature("mean_leader_distance", 1, "mean |p_L - p_i| over alive members", "units"),
            Feature("mean_principles", 15, "mean of [ali, coh, sep, lead, avo] over alive members", "as above"),
            Feature("near_obstacle_fraction", 1, "fraction of alive members with a non-zero avoidance vector", "1"),
        ),
        action_size=5,
        action_low=WEIGHT_LOW,
        action_high=WEIGHT_HIGH,
        observe=_obs_central,
        steer=_steer_central,
        per_drone=False,
    ),
    Approach(
        name="vector1",
        description="movement vector I: direction from raw neighbour and obstacle features",
        features=(
            _DIST_L,
            _vec("leader_unit", "unit(p_L - p_i)", "1"),
            _vec("velocity", "own velocity v_i", "units/step"),
            Feature(
                "neighbours",
                4 * N_NEIGHBOURS,
                "10 nearest drones within R, nearest first: (distance, unit(p_j - p_i)), zero-padded",
                "units, 1",
            ),
            Feature(
                "obstacles",
                4 * N_OBSTACLES,
                "5 nearest obstacle centres within R, nearest first: (distance, unit(c_k - p_i)), zero-padded",
                "units, 1",
            ),
        ),
        action_size=3,
        action_low=-1.0,
        action_high=1.0,
        observe=_obs_vector1,
        steer=_steer_vector,
    ),
    Approach(
        name="vector2",
        description="movement vector II: direction from the principle vectors",
        features=(_DIST_L,) + _PRINCIPLES[1:],
        action_size=3,
        action_low=-1.0,
        action_high=1.0,
        observe=_obs_vector2,
        steer=_steer_vector,
        truncation=_far_from_leader,
    ),
    Approach(
        name="yawpitch",
        description="yaw/pitch rates: each member turns like the leader (paper's future work)",
        features=(_DIST_L,) + _PRINCIPLES[1:] + (_vec("direction", "own unit direction d_i", "1"),),
        action_size=2,
        action_low=-1.0,
        action_high=1.0,
        observe=_obs_yawpitch,
        steer=_steer_yawpitch,
    ),
)


# ----------------------------------------------- the formation rule and the hybrid
def _steer_formation(params, state, action):
    return formation.formation_directions(params, state, action)


FORMATION = Approach(
    name="formation",
    description="a fixed formation rule from the five principles (not learned; jaxflock.task.formation)",
    features=(),
    action_size=len(formation.GAIN_NAMES),
    action_low=0.0,
    action_high=float("inf"),
    observe=BOIDS.observe,
    steer=_steer_formation,
)

#: The hybrid approach's residual; the name ``hybrid`` (and the shipped model
#: ``hybrid_small``) means exactly it and the default gains.
DEFAULT_RESIDUAL = 0.5


def hybrid_approach(
    gains: "formation.Formation | None" = None, residual: float = DEFAULT_RESIDUAL, name: str | None = None
) -> Approach:
    """An approach that learns a correction to the formation rule.

    Observation: movement vector I's 67 values, then the rule's unit
    direction (3). Action: 3 in [-1, 1]; direction
    ``normalise(rule + residual * action)``, so with ``residual < 1`` the
    network can bend the rule's direction by at most ``asin(residual *
    sqrt(3))`` (60 degrees at 0.5) but never reverse it.

    A run records an approach by its name, so only the defaults may be called
    ``hybrid``: other gains or another residual need a name of their own.
    """
    gains = formation.check_formation(gains)
    if not formation.is_number(residual) or not 0 < residual <= 10:
        raise ValueError(f"hybrid residual must be a number in (0, 10], got {residual!r}")
    default = gains == formation.Formation() and float(residual) == DEFAULT_RESIDUAL
    name = ("hybrid" if default else None) if name is None else name
    if name is None:
        raise ValueError("a hybrid with other gains or another residual needs a name of its own (name=...)")
    if name in SHIPPED and not (name == "hybrid" and default):
        raise ValueError(f"approach name {name!r} belongs to a shipped approach; choose another name")
    values = tuple(getattr(gains, n) for n in formation.GAIN_NAMES)  # an array only when traced
    scale = float(residual)

    def observe(params, state):
        rule = formation.formation_directions(params, state, jnp.asarray(values))
        return jnp.concatenate([_obs_vector1(params, state), _masked(state, rule)], axis=1)

    def steer(params, state, action):
        rule = formation.formation_directions(params, state, jnp.asarray(values))
        a = jnp.clip(action, -1.0, 1.0).astype(state.dir.dtype)
        return unit_or(rule + scale * a, rule)

    return Approach(
        name=name,
        description=f"the formation rule plus a learned correction of at most {scale:g} per axis",
        features=VECTOR1.features + (Feature("formation", 3, "the formation rule's unit direction", "1"),),
        action_size=3,
        action_low=-1.0,
        action_high=1.0,
        observe=observe,
        steer=steer,
    )


#: The names of the approaches jaxflock ships, in table order.
SHIPPED = tuple(a.name for a in (BOIDS, WEIGHTS, CENTRAL, VECTOR1, VECTOR2, YAWPITCH, FORMATION)) + ("hybrid",)
HYBRID = hybrid_approach()

#: The registry: the command line's handles (name -> Approach). Add to it with
#: :func:`register_approach`; code that has a value passes the value.
APPROACHES: dict[str, Approach] = {
    a.name: a for a in (BOIDS, WEIGHTS, CENTRAL, VECTOR1, VECTOR2, YAWPITCH, FORMATION, HYBRID)
}


def register_approach(approach: Approach, replace: bool = False) -> Approach:
    """Give ``approach`` a command-line handle (its name); returns it.

    A name already taken by another value is refused unless ``replace`` (the
    shipped approaches never are: their names belong to the shipped models)."""
    if not isinstance(approach, Approach):
        raise ValueError(f"register_approach takes an Approach, got {type(approach).__name__}")
    if not isinstance(replace, bool):  # "no" would mean True
        raise ValueError(f"replace must be True or False, got {replace!r}")
    old = APPROACHES.get(approach.name)
    if old is not None and old != approach:
        if approach.name in SHIPPED:
            raise ValueError(f"approach name {approach.name!r} belongs to a shipped approach; choose another name")
        if not replace:
            raise ValueError(
                f"approach name {approach.name!r} is taken by another approach; pass replace=True "
                "to point it at this one"
            )
    APPROACHES[approach.name] = approach
    return approach


def get(approach: "Approach | str") -> Approach:
    """The approach of a value (itself) or of a registered name."""
    if isinstance(approach, Approach):
        return approach
    if isinstance(approach, str) and approach in APPROACHES:
        return APPROACHES[approach]
    raise ValueError(
        f"unknown approach {approach!r}: use one of {', '.join(APPROACHES)} "
        "(or register your own with jaxflock.register_approach; on the command line, "
        "--import FILE runs the file that registers it)"
    )
