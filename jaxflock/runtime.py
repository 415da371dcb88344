"""Process-level set-up shared by the CLI, tests, benchmarks and notebooks:
JAX's persistent compilation cache and a description of the machine."""

from __future__ import annotations

import contextlib
import math
import os
import platform
import signal
import sys
import threading


@contextlib.contextmanager
def quiet_native_stdout():
    """Silence what C code prints to file descriptor 1 meanwhile (PyBullet
    prints its build time on import and "argv[0]=" on connect)."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):  # no real descriptor 1: nothing to silence
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        _flush_c_stdio()  # C's stdout buffer still holds the text: flush it into /dev/null
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def quiet_cache_warnings() -> None:
    """Hide XLA's C++ log lines unless the user chose a level.

    jaxlib 0.9 logs two ERROR lines ("Target machine feature +prefer-no-gather
    is not supported") every time it loads a CPU executable from the
    persistent cache: the flags are LLVM tuning hints, not CPU features, and
    the loaded program is the one that was compiled. Call this before jax is
    imported; Python-level errors are unaffected.
    """
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")


def _flush_c_stdio() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


def enable_compilation_cache(path: str | None = None) -> str:
    """Turn on JAX's persistent compilation cache (idempotent).

    The directory is ``path``, else ``$JAXFLOCK_CACHE_DIR``, else
    ``~/.cache/jaxflock/xla``.
    """
    import jax

    path = (
        path
        or os.environ.get("JAXFLOCK_CACHE_DIR")
        or os.path.join(os.path.expanduser("~"), ".cache", "jaxflock", "xla")
    )
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    # cache everything that took noticeable time to compile, however small
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    """Cores, CPU model and the JAX backend, for results files."""
    import jax

    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
    }


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (MemAvailable), or None if unknown."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def format_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.3g} PiB"


@contextlib.contextmanager
def deferred_interrupt():
    """Hold Ctrl-C (SIGINT) until the block has finished, then raise
    KeyboardInterrupt: for writes that must complete or not start, such as a
    checkpoint save whose worker threads would otherwise die mid-write."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


class GracefulInterrupt:
    """Ctrl-C that stops a long job at its next safe point.

    Inside the ``with`` block the first SIGINT only sets ``requested``;
    :meth:`check`, called at safe points (after an iteration and its
    checkpoint), raises KeyboardInterrupt then. A KeyboardInterrupt raised at
    an arbitrary moment can land in a garbage-collection callback, where
    Python prints and ignores it, or cut a write short. A second Ctrl-C
    raises at once.
    """

    def __init__(self):
        self.requested = False
        self._previous = None

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        return False

    def check(self) -> None:
        if self.requested:
            raise KeyboardInterrupt


def progress_printer(label: str = "", stream=None, min_interval: float = 1.0):
    """A ``progress`` callback printing one updating line (a line per update
    when the stream is not a terminal)."""
    stream = stream or sys.stderr
    tty = hasattr(stream, "isatty") and stream.isatty()
    last = [0.0]

    def show(done: int, total: int, seconds: float):
        if done < total and seconds - last[0] < min_interval:
            return
        last[0] = seconds
        rate = done / seconds if seconds > 0 else math.inf
        eta = (total - done) / rate if rate > 0 else math.inf
        line = f"{label}step {done}/{total} ({100 * done / total:3.0f}%)  {rate:,.0f} steps/s  eta {eta:4.1f}s"
        stream.write(("\r" + line) if tty else (line + "\n"))
        if tty and done >= total:
            stream.write("\n")
        stream.flush()

    return show
