"""The step's pair loop as a hand-written CPU kernel (an XLA FFI custom call).

XLA's CPU code for the masked sums over the 30 partners is a scalar loop per
output element at the add latency (``benchmarks/NOTES.md``); this kernel runs
the same loop over drones i for each partner j, 16 lanes at a time, and splits
the swarms over XLA's thread pool. It computes what :func:`pair_terms_reference`
computes: the contact flags and counts exactly, the sums in partner order, bit
for bit a plain float32 loop, while XLA's fused sums take another order and
differ from it by an ulp (tested). Trajectories with and without it therefore
part after enough steps of a chaotic flock, so it is opt-in.

It is asked for with ``JAXFLOCK_PAIR_KERNEL=1`` (read when a step is traced),
built from ``pair_kernel.cc`` with the machine's C++ compiler on first use
(into ``~/.cache/jaxflock``, keyed by source, build flags, jaxlib and CPU) and
used only where it applies: float32, all-pairs swarms, a CPU device. Anywhere
else, and without a compiler, the step uses the reference JAX code.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import subprocess
import sys

import jax
import jax.numpy as jnp

from . import neighbours

TARGET = "jaxflock_pair_terms"
SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "pair_kernel.cc")
# no contraction into fused multiply-adds: the sums stay those of a plain loop
FLAGS = ("-O3", "-march=native", "-ffp-contract=off", "-fopenmp-simd", "-std=c++17", "-shared", "-fPIC")


def pair_terms_reference(diff, d2, vel, alive, moving, other_hit, collide_r2, perceive_r2):
    """The reference: drone-hit flags, and the neighbour count and sums under
    the survivors' mask, for one swarm.

    Args:
      diff, d2: [N, N, 3] offsets ``p_j - p_i`` and [N, N] squared distances.
      vel: [N, 3] velocities.
      alive, moving: [N] alive before the step, and moving in it.
      other_hit: [N] hit by an obstacle or the floor at the new positions.
      collide_r2, perceive_r2: ``(2 r_d)^2`` and ``R^2``.
    Returns:
      drone [N] bool (never the leader), count [N], sum_diff [N, 3], sum_vel [N, 3].
    """
    n = d2.shape[0]
    drone = jnp.any(neighbours.others_alive(moving) & (d2 < collide_r2), axis=1) & (jnp.arange(n) > 0)
    survivors = alive & ~(moving & (drone | other_hit))
    maskf = (neighbours.others_alive(survivors) & (d2 < perceive_r2)).astype(vel.dtype)
    count = jnp.sum(maskf, axis=1)
    sum_diff = jnp.sum(maskf[:, :, None] * diff, axis=1)
    sum_vel = jnp.sum(maskf[:, :, None] * vel[None], axis=1)
    return drone, count, sum_diff, sum_vel


def _library_path() -> str:
    import jaxlib

    with open(SOURCE, "rb") as fh:
        source = fh.read()
    key = hashlib.sha256(source + " ".join(FLAGS).encode() + jaxlib.__version__.encode()
                         + platform.machine().encode() + _cpu_flags().encode()).hexdigest()[:16]
    cache = os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "jaxflock")
    return os.path.join(cache, f"pair_kernel_{key}.so")


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return line
    except OSError:
        pass
    return platform.processor()


def _build(path: str) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    cmd = [os.environ.get("CXX", "c++"), *FLAGS, f"-I{jax.ffi.include_dir()}", SOURCE, "-o", tmp]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if proc.returncode:
        raise RuntimeError(proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "compiler failed")
    os.replace(tmp, path)  # atomic: another process may be building the same file


@functools.lru_cache(maxsize=None)
def available() -> bool:
    """Whether the kernel is built and registered (once per process)."""
    if sys.platform != "linux":
        return False
    import ctypes

    path = _library_path()
    try:
        if not os.path.exists(path):
            _build(path)
        library = ctypes.cdll.LoadLibrary(path)
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(library.JaxflockPairTerms), platform="cpu")
    except (OSError, RuntimeError, subprocess.SubprocessError, AttributeError) as err:
        sys.stderr.write(f"jaxflock: the CPU pair kernel is not available ({err}); using the JAX step\n")
        return False
    return True


def _kernel(pos, vel, alive, moving, other_hit, collide_r2, perceive_r2):
    n = pos.shape[-2]
    lead = pos.shape[:-2]
    out = (jax.ShapeDtypeStruct(lead + (n,), jnp.bool_), jax.ShapeDtypeStruct(lead + (n,), pos.dtype),
           jax.ShapeDtypeStruct(lead + (n, 3), pos.dtype), jax.ShapeDtypeStruct(lead + (n, 3), pos.dtype))
    call = jax.ffi.ffi_call(TARGET, out, vmap_method="broadcast_all")
    return call(pos, vel, alive, moving, other_hit, jnp.asarray(collide_r2, pos.dtype),
                jnp.asarray(perceive_r2, pos.dtype))


def requested() -> bool:
    """Whether this process asked for the kernel (``JAXFLOCK_PAIR_KERNEL=1``)."""
    return os.environ.get("JAXFLOCK_PAIR_KERNEL", "0") == "1"


def applies(pos: jax.Array) -> bool:
    """Whether the kernel can stand in for the reference here: float32 and built."""
    return pos.dtype == jnp.float32 and available()


def enabled(pos: jax.Array) -> bool:
    """Whether the step uses the kernel for these positions: asked for, and it applies."""
    return requested() and applies(pos)


def pair_terms(pos, diff, d2, vel, alive, moving, other_hit, collide_r2, perceive_r2):
    """:func:`pair_terms_reference` of one swarm, by the kernel on CPU devices
    (float32, where built) and by the reference elsewhere."""
    def reference(*_):
        return pair_terms_reference(diff, d2, vel, alive, moving, other_hit, collide_r2, perceive_r2)

    if not applies(pos):
        return reference()
    return jax.lax.platform_dependent(pos, cpu=lambda p: _kernel(p, vel, alive, moving, other_hit, collide_r2,
                                                                  perceive_r2),
                                      default=reference)
