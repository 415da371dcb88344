"""Hand-written CPU kernels (XLA FFI custom calls) built from C++ sources in the
package with the machine's compiler on first use.

The shared library goes to ``~/.cache/jaxflock`` (``$XDG_CACHE_HOME/jaxflock``),
named by a hash of the source and the headers it includes, the build flags,
jaxlib's version and the CPU's flags, so a changed source or another machine
builds afresh; the file is
written under a temporary name and renamed (atomic), so parallel processes
building the same kernel are safe. Without a compiler, or off Linux, a
kernel is not available and its callers use the JAX code.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import subprocess
import sys

import jax

# headers the kernels include, hashed into every kernel's name so that a change rebuilds
HEADERS = tuple(
    os.path.join(os.path.dirname(os.path.abspath(__file__)), name) for name in ("kernel_field.h", "kernel_parallel.h")
)
COMMON_FLAGS = (
    "-O3",
    "-march=native",
    "-mprefer-vector-width=512",
    "-fno-math-errno",
    "-fno-trapping-math",
    "-std=c++17",
    "-shared",
    "-fPIC",
    # warnings are errors in our code; XLA's FFI headers come in with -isystem (theirs are not ours)
    "-Wall",
    "-Wextra",
    "-Werror",
    # GCC notes that a 512-bit vector return changes the ABI on CPUs without AVX-512: our
    # vector helpers are internal to one library, so no caller across an ABI boundary exists
    "-Wno-psabi",
)


def _cpu_flags() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("flags"):
                    return line
    except OSError:
        pass
    return platform.processor()


def library_path(source: str, flags: tuple[str, ...]) -> str:
    """Where the library built from ``source`` with ``flags`` lives."""
    import jaxlib

    text = b""
    for name in (source, *HEADERS):
        with open(name, "rb") as fh:
            text += fh.read()
    key = hashlib.sha256(
        text
        + " ".join(flags).encode()
        + jaxlib.__version__.encode()
        + platform.machine().encode()
        + _cpu_flags().encode()
    ).hexdigest()[:16]
    cache = os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "jaxflock")
    name = os.path.splitext(os.path.basename(source))[0]
    return os.path.join(cache, f"{name}_{key}.so")


def _build(source: str, flags: tuple[str, ...], path: str) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    cmd = [os.environ.get("CXX", "c++"), *flags, "-isystem", jax.ffi.include_dir(), source, "-o", tmp]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if proc.returncode:
        raise RuntimeError(proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "compiler failed")
    os.replace(tmp, path)  # atomic: another process may be building the same file


@functools.lru_cache(maxsize=None)
def load(source: str, flags: tuple[str, ...], targets: tuple[tuple[str, str], ...], what: str, instead: str) -> bool:
    """Build (if needed) and load ``source``, registering each (FFI target,
    exported symbol) of ``targets`` for CPU; once per process. False, with one
    line on stderr naming ``what``, the reason and what is used ``instead``,
    where that fails."""
    if sys.platform != "linux":
        return False
    path = library_path(source, flags)
    try:
        if not os.path.exists(path):
            _build(source, flags, path)
        library = ctypes.cdll.LoadLibrary(path)
        for target, symbol in targets:
            jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(library, symbol)), platform="cpu")
    except (OSError, RuntimeError, subprocess.SubprocessError, AttributeError) as err:
        sys.stderr.write(f"jaxflock: the {what} is not available ({err}); using {instead}\n")
        return False
    return True


@functools.lru_cache(maxsize=None)
def one_device(what: str, instead: str) -> bool:
    """XLA cannot split a custom call over a mesh: with several devices it would
    gather every environment onto each device and compute them all there."""
    count = jax.device_count()
    if count > 1:
        sys.stderr.write(f"jaxflock: the {what} runs on one device, this process has {count}; using {instead}\n")
    return count == 1
