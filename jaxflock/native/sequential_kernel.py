"""SPEC 7's sequential update as one hand-written CPU kernel (an XLA FFI
custom call): the loop over the drones in index order, each steering from the
others' current positions, tested for contacts before it moves and moving at
once, and the survivors' principle vectors at the step's end.

The loop is natural in C++ and costly in XLA (a ``lax.scan`` over the drones,
each iteration a dozen small fusions: ``benchmarks/results/step_cost_rules.json``).
The JAX code (:func:`jaxflock.sim.sequential.step_reference`) is the
definition; this kernel computes the same functions, summed in partner and
candidate order, so the two agree to float32 rounding (tested) and a chaotic
flock parts after enough steps: another draw of the same rules, as with the
step kernel (:mod:`jaxflock.native.step_kernel`). It is asked for by the same
recorded setting (``EnvParams.step_kernel``: ``--step-kernel``,
``FlockEnv(..., step_kernel=True)``, ``PPOConfig.step_kernel``) and used only
where it applies: float32, one CPU device, built, and a steering it knows,
which is weights on the principle vectors (boids, the weights approaches) or
directions fixed at the step's snapshot (the movement vectors, yaw/pitch);
anywhere else the JAX sequential step runs.
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp

from . import build as native
from . import step_kernel

TARGET = "jaxflock_sequential_step"
SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "sequential_kernel.cc")
FLAGS = step_kernel.FLAGS
WHAT = "CPU sequential kernel"
#: The avoidance modes by the kernel's number.
AVOIDANCES = ("obstacles", "drones", "bodies")


def available() -> bool:
    """Whether the kernel is built and registered (once per process)."""
    return native.load(SOURCE, FLAGS, ((TARGET, "JaxflockSequentialStep"),), WHAT, "the JAX sequential step")


def applies(pos: jax.Array) -> bool:
    """Whether the kernel can stand in for the JAX code here: float32, one device, built."""
    return pos.dtype == jnp.float32 and native.one_device(WHAT, "the JAX sequential step") and available()


def _kernel(pos, dir, alive, weights, fixed, leader, angles, active, speed, field, attrs):
    n = pos.shape[-2]
    out = (
        jax.ShapeDtypeStruct((n, 3), pos.dtype),
        jax.ShapeDtypeStruct((n, 3), pos.dtype),
        jax.ShapeDtypeStruct((n,), jnp.int8),
        jax.ShapeDtypeStruct((n, 5, 3), pos.dtype),
    )
    call = jax.ffi.ffi_call(TARGET, out, vmap_method="expand_dims")
    return call(pos, dir, alive, weights, fixed, leader, angles, active, speed, *field, **attrs)


def sequential_step(
    pos,
    dir,
    alive,
    weights,
    fixed,
    leader_dir,
    angles,
    active,
    speed,
    grid,
    centres,
    radii,
    drone_radius,
    perception_radius,
    rules,
    reference,
):
    """One sequential step's new positions [N, 3], directions [N, 3], removal
    kinds [N] int8 and principle vectors [N, 5, 3], by the kernel on CPU
    devices and by ``reference()`` (the JAX code) elsewhere.

    Args:
      pos, dir, alive: the swarm at the step's start ([N, 3], [N, 3], [N]).
      weights: [N, 5] each member's weights on its principle vectors, or None;
      fixed: [N, 3] each member's new direction (when ``weights`` is None).
      leader_dir: [3] the leader's new heading; angles: [4] its yaw and pitch
        before the step (its body's until it moves) and after.
      active: the episode goes on; speed: units per step.
      rules: the :class:`~jaxflock.sim.rules.Rules` (sequential).
    """
    if not applies(pos):
        return reference()
    by_weights = weights is not None
    f32 = functools.partial(jnp.asarray, dtype=pos.dtype)
    n = pos.shape[-2]
    weights = f32(weights) if by_weights else jnp.zeros((n, 5), pos.dtype)
    fixed = jnp.zeros((n, 3), pos.dtype) if by_weights else f32(fixed)
    field, attrs = step_kernel.field_arguments(pos, grid, centres, radii, drone_radius, perception_radius)
    attrs.update(
        boxes=int(rules.contacts != "spheres"),
        stepped=int(rules.contacts == "boxes-stepped"),
        both=int(rules.removal == "both"),
        protect=int(rules.leader == "protected"),
        avoid=AVOIDANCES.index(rules.avoidance),
        by_weights=int(by_weights),
    )
    args = (dir, alive, weights, fixed, f32(leader_dir), f32(angles), jnp.asarray(active, bool), f32(speed))
    return jax.lax.platform_dependent(pos, cpu=lambda p: _kernel(p, *args, field, attrs), default=lambda _: reference())
