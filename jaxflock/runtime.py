"""Process-level set-up shared by the CLI, tests, benchmarks and notebooks:
JAX's persistent compilation cache and a description of the machine."""

from __future__ import annotations

import contextlib
import math
import os
import platform
import signal
import sys
import tempfile
import threading


@contextlib.contextmanager
def quiet_native_stdout(streams: tuple[int, ...] = (1,)):
    """Silence what C code prints to file descriptor 1 meanwhile (PyBullet
    prints "argv[0]=" on connect); ``streams=(1, 2)`` silences descriptor 2
    too (PyBullet prints its build time to stderr on import)."""
    saved = {}
    try:
        sys.stdout.flush()
        sys.stderr.flush()
        for fd in streams:
            saved[fd] = os.dup(fd)
    except (OSError, ValueError):  # no real descriptor: nothing to silence
        for dup in saved.values():
            os.close(dup)
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        for fd in streams:
            os.dup2(devnull, fd)
        yield
    finally:
        _flush_c_stdio()  # C's buffers still hold the text: flush it into /dev/null
        for fd, dup in saved.items():
            os.dup2(dup, fd)
            os.close(dup)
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


#: Whether the user chose XLA's C++ log level: the variable as it was when
#: jaxflock was first imported (jax's import sets it to "1" itself, so a "1"
#: found after jax was imported is jax's, not the user's).
USER_CHOSE_XLA_LOG_LEVEL = "TF_CPP_MIN_LOG_LEVEL" in os.environ and not (
    "jax" in sys.modules and os.environ.get("TF_CPP_MIN_LOG_LEVEL") == "1"
)


def quiet_xla_logs() -> None:
    """The library's version of :func:`quiet_cache_warnings`, for a process
    where JAX is already imported (a notebook, a script): XLA's C++ logging
    is set to fatal-only at run time, unless the user chose a level with
    ``TF_CPP_MIN_LOG_LEVEL``. jaxlib logs four ~3 KB ERROR lines ("... could
    lead to SIGILL") on every program it loads from a persistent compilation
    cache; the loaded program is the one compiled, the lines are noise.
    Python-level errors are unaffected. Changes no environment variable."""
    if USER_CHOSE_XLA_LOG_LEVEL:
        return
    try:
        from jax._src.lib import utils  # jax's own hook for its jax_logging_level setting
    except ImportError:
        return
    setter = getattr(utils, "absl_set_min_log_level", None)
    if setter is not None:
        setter(3)


def quiet_library_logs() -> None:
    """Keep orbax's and absl's log lines (INFO chatter, ERROR lines when a
    write fails) off the terminal: jaxflock reports faults in its own one
    line. Python's ``logging`` carries absl's records, so no import is needed."""
    import logging

    logging.getLogger("absl").setLevel(logging.CRITICAL)
    # matplotlib warns twice when its config folder cannot be made (a read-only HOME)
    # and then makes a temporary one itself: make it first, silently
    if "MPLCONFIGDIR" not in os.environ:
        default = os.path.join(os.path.expanduser("~"), ".config", "matplotlib")
        if _unusable_dir(default):
            os.environ["MPLCONFIGDIR"] = tempfile.mkdtemp(prefix="jaxflock-matplotlib-")


def _flush_c_stdio() -> None:
    try:
        import ctypes

        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


def enable_compilation_cache(path: str | None = None, warn=None) -> str | None:
    """Turn on JAX's persistent compilation cache (idempotent).

    The directory is ``path``, else ``$JAXFLOCK_CACHE_DIR``, else
    ``~/.cache/jaxflock/xla``. A directory that cannot be used (a file is
    there, it is read-only, ``HOME`` is read-only) only costs speed: the
    cache stays off, ``warn`` (default: one line on stderr) says why, and
    None is returned.
    """
    path = (
        path
        or os.environ.get("JAXFLOCK_CACHE_DIR")
        or os.path.join(os.path.expanduser("~"), ".cache", "jaxflock", "xla")
    )
    problem = _unusable_dir(path)
    if problem:
        (warn or _warn_line)(f"compilation cache {path!r} is not usable ({problem}); running without it")
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    # cache everything that took noticeable time to compile, however small
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path


def _warn_line(text: str) -> None:
    print(f"jaxflock: warning: {text}", file=sys.stderr, flush=True)


def _unusable_dir(path: str) -> str | None:
    """Why ``path`` cannot serve as a writable directory, or None."""
    try:
        os.makedirs(path, exist_ok=True)
    except FileExistsError:
        return "a file is in the way"
    except OSError as err:
        return err.strerror or str(err)
    if not os.path.isdir(path):
        return "not a directory"
    try:
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=path)
        os.close(fd)
        os.remove(probe)
    except OSError as err:
        return err.strerror or str(err)
    return None


class _MainThreadOnly:
    """``sys.stderr`` for the main thread only; other threads' text is dropped."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text):
        if threading.current_thread() is threading.main_thread():
            return self._stream.write(text)
        return len(text)

    def __getattr__(self, name):
        return getattr(self._stream, name)


@contextlib.contextmanager
def worker_threads_muted():
    """Drop what threads other than the main one print on ``sys.stderr``
    meanwhile, and for good if the block fails.

    When orbax (tensorstore) fails to read a checkpoint, its asyncio loop
    closes while worker callbacks are pending; they then print "Event loop is
    closed" tracebacks, before and after the one-line error the failure
    becomes. Nothing of jaxflock's own prints from a worker thread."""
    previous = sys.stderr
    if isinstance(previous, _MainThreadOnly):
        yield
        return
    sys.stderr = _MainThreadOnly(previous)
    try:
        yield
    except BaseException:
        raise  # stays muted: the pending callbacks still fire while the error is reported
    else:
        if isinstance(sys.stderr, _MainThreadOnly) and sys.stderr._stream is previous:
            sys.stderr = previous


def deliver_lost_interrupts() -> None:
    """Make a Ctrl-C that Python would drop stop the program after all.

    A KeyboardInterrupt raised while a garbage-collection callback or a
    ``__del__`` runs (XLA registers one of each) is printed as "Exception
    ignored in ..." and dropped, and the program runs on to the end with exit
    0. Such exceptions go through ``sys.unraisablehook``: there the signal is
    sent again, from a thread, so that it lands in ordinary code. Idempotent.
    """
    previous = sys.unraisablehook
    if getattr(previous, "_jaxflock", False):
        return

    def hook(unraisable):
        if unraisable.exc_type is not None and issubclass(unraisable.exc_type, KeyboardInterrupt):
            threading.Timer(0.01, os.kill, (os.getpid(), signal.SIGINT)).start()
            return
        previous(unraisable)

    hook._jaxflock = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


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
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield  # not ours to handle: another thread's block, or the parent chose to ignore Ctrl-C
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


def quiet_mujoco_import() -> None:
    """Import ``mujoco.mjx`` (brax imports it) with its stdout muted: it prints
    two lines when its optional GPU package 'warp' is absent. Call before the
    first brax import; a missing mujoco is brax's concern, not ours."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()):
        try:
            import mujoco.mjx  # noqa: F401
        except ImportError:
            pass
