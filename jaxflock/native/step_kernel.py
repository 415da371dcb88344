"""Steps (3) and (4) of a step, for the members, as one hand-written CPU
kernel (an XLA FFI custom call): obstacle and drone contacts, removal kinds,
the neighbour sums over the survivors and the five principle vectors; and a
second one for movement vector I's nearest drones and obstacles
(:func:`nearest_features`, equal to the JAX code bit for bit).

XLA's CPU code for the step's masked sums is a scalar loop per output element
at the add latency, and its obstacle part gathers and reduces through a
dozen fusions (``benchmarks/NOTES.md``); this kernel does the whole of
:func:`jaxflock.sim.dynamics.member_terms_reference` in one pass per swarm, 16
drones at a time, and splits the swarms over XLA's thread pool. The flags and
kinds equal the JAX code exactly; the sums are taken in partner (and
candidate) order, bit for bit a plain float32 loop (tested), while XLA
vectorises its fused sums with reassociation and so takes another order, an
ulp away. Trajectories with and without it therefore part after enough steps
of a chaotic flock, so it is opt-in.

It is asked for per run (``FlockEnv(..., step_kernel=True)``, ``--step-kernel``: a
static field of :class:`~jaxflock.sim.dynamics.EnvParams`, so programs with and
without it are compiled and cached apart; :mod:`jaxflock.native.kernels` makes the
choice), and is built from ``step_kernel.cc`` with the machine's C++ compiler
on first use (into ``~/.cache/jaxflock``, keyed by source, build flags, jaxlib
and CPU) and used only where it applies: float32, all-pairs swarms, a process
with one CPU device (XLA would run a custom call whole on every device of a
mesh). Anywhere else, and without a compiler, the step uses the JAX code.
With it a trained policy's network runs in the SGD kernel's forward too
(:func:`jaxflock.native.mlp_kernel.infer`, see
:func:`jaxflock.task.policies.member_directions`).
"""

from __future__ import annotations

import functools
import os

import jax
import jax.numpy as jnp

from . import build as native

TARGET = "jaxflock_member_terms"
NEAREST_TARGET = "jaxflock_nearest_features"
SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "step_kernel.cc")
# no contraction into fused multiply-adds: the sums stay those of a plain loop;
# 512-bit vectors: one register holds the 16 drones of a block
# (no errno from sqrt and no trapping maths, or its loops would not vectorise;
# the IEEE results are the same)
FLAGS = native.COMMON_FLAGS + ("-ffp-contract=off", "-fopenmp-simd")
WHAT = "CPU step kernel"


def available() -> bool:
    """Whether the kernel is built and registered (once per process)."""
    return native.load(
        SOURCE,
        FLAGS,
        ((TARGET, "JaxflockMemberTerms"), (NEAREST_TARGET, "JaxflockNearestFeatures")),
        WHAT,
        "the JAX step",
    )


def applies(pos: jax.Array) -> bool:
    """Whether the kernel can stand in for the JAX code here: float32, one device, built."""
    return pos.dtype == jnp.float32 and native.one_device(WHAT, "the JAX step") and available()


def field_arguments(pos, grid, centres, radii, drone_radius, perception_radius) -> tuple[tuple, dict]:
    """The kernels' obstacle-field arguments and the grid's dimensions as attributes."""
    f32 = functools.partial(jnp.asarray, dtype=pos.dtype)
    nx, ny, nz = grid.dims
    return (
        (
            grid.cells.astype(jnp.int32),
            f32(centres),
            f32(radii),
            f32(grid.origin),
            f32(grid.inv_cell),
            f32(drone_radius),
            f32(perception_radius),
        ),
        {"nx": nx, "ny": ny, "nz": nz},
    )


def _call(target: str, out, *args, **attrs):
    # unbatched arguments (one scene's field shared by every environment) get
    # size-1 leading dimensions instead of a copy per environment
    return jax.ffi.ffi_call(target, out, vmap_method="expand_dims")(*args, **attrs)


def _kernel(pos, vel, alive, moving, grid, centres, radii, drone_radius, perception_radius, drones):
    n = pos.shape[-2]
    out = (jax.ShapeDtypeStruct((n,), jnp.int8), jax.ShapeDtypeStruct((n, 5, 3), pos.dtype))
    field, attrs = field_arguments(pos, grid, centres, radii, drone_radius, perception_radius)
    return _call(TARGET, out, pos, jnp.asarray(vel, pos.dtype), alive, moving, *field, **attrs, drones=int(drones))


def member_terms(
    pos, vel, alive, moving, grid, centres, radii, drone_radius, perception_radius, reference, avoidance="drones"
):
    """Removal kinds [N] int8 and principle vectors [N, 5, 3] of one swarm, by
    the kernel on CPU devices and by ``reference()`` (the JAX code) elsewhere.

    Args:
      pos, vel: [N, 3] new positions and velocities (float32).
      alive, moving: [N] alive before the step, and moving in it.
      grid, centres, radii: the field's obstacle grid, [M + 1, 3] centres and [M + 1] radii.
      drone_radius, perception_radius: r_d and R.
      reference: the JAX computation of the same, for other devices.
      avoidance: the rule set's avoidance, ``"drones"`` or ``"obstacles"``.
    """
    if avoidance not in ("drones", "obstacles"):
        raise ValueError(f"the step kernel computes avoidance of drones or obstacles, not {avoidance!r}")
    if not applies(pos):
        return reference()
    args = (vel, alive, moving, grid, centres, radii, drone_radius, perception_radius, avoidance == "drones")
    return jax.lax.platform_dependent(pos, cpu=lambda p: _kernel(p, *args), default=lambda _: reference())


def _nearest_kernel(pos, alive, grid, centres, radii, drone_radius, perception_radius, k_drones, k_obstacles):
    n = pos.shape[-2]
    out = (jax.ShapeDtypeStruct((n, k_drones, 4), pos.dtype), jax.ShapeDtypeStruct((n, k_obstacles, 4), pos.dtype))
    field, attrs = field_arguments(pos, grid, centres, radii, drone_radius, perception_radius)
    return _call(NEAREST_TARGET, out, pos, alive, *field, **attrs)


def nearest_features(
    pos, alive, grid, centres, radii, drone_radius, perception_radius, k_drones, k_obstacles, reference
):
    """Movement vector I's (distance, unit direction) of the ``k_drones`` nearest
    drones [N, k_drones, 4] and ``k_obstacles`` nearest obstacle centres
    [N, k_obstacles, 4] within R, by the kernel on CPU devices and by
    ``reference()`` (:func:`jaxflock.task.nearest.nearest_features`) elsewhere.
    The same selection as ``lax.top_k`` (ties to the lower index) and the same
    arithmetic, so equal to the JAX code bit for bit (tested)."""
    if not applies(pos):
        return reference()
    args = (alive, grid, centres, radii, drone_radius, perception_radius, k_drones, k_obstacles)
    return jax.lax.platform_dependent(pos, cpu=lambda p: _nearest_kernel(p, *args), default=lambda _: reference())
