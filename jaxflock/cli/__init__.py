"""Command line: ``jaxflock simulate`` (and ``python -m jaxflock simulate``).

Every bad input ends in one line ``jaxflock: error: ...`` naming the value,
and exit code 2.

This module builds the parser and runs ``main``; each command lives in its
own module (``jaxflock.cli.simulate``, ``.evaluate``, ``.replay``,
``.record``, ``.train``, ``.models``, ``.layouts``, ``.make_paths``, each
with ``run(args)``), imported only when ``main`` dispatches to it, so that
``import jaxflock.cli`` imports no JAX and logging is set up first.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from ..runtime import (
    deferred_interrupt,
    deliver_lost_interrupts,
    enable_compilation_cache,
    quiet_cache_warnings,
    quiet_library_logs,
)
from .args import CliError, attach_dash_values
from .user_code import load as load_user_code

__all__ = ["CliError", "build_parser", "main"]


# ------------------------------------------------------------------ commands
def _command(module: str):
    """``cmd_<module>(args)``: import ``jaxflock.cli.<module>`` and run it."""

    def cmd(args) -> int:
        return importlib.import_module(f"{__name__}.{module}").run(args)

    cmd.__name__ = cmd.__qualname__ = f"cmd_{module}"
    cmd.__doc__ = f"Run ``jaxflock.cli.{module}``."
    return cmd


# looked up when the parser is built, so a test can replace one
cmd_simulate = _command("simulate")
cmd_replay = _command("replay")
cmd_evaluate = _command("evaluate")
cmd_record = _command("record")
cmd_train = _command("train")
cmd_models = _command("models")
cmd_layouts = _command("layouts")
cmd_make_paths = _command("make_paths")

#: Names this module had before the commands got their own modules, loaded on first use.
_LAZY = {
    "resolve_policy": "common",
    "build_scenes": "common",
    "world_config": "common",
    "check_suite": "common",
    "print_table": "simulate",
    "SIMULATE_FILES": "simulate",
    "print_side_by_side": "replay",
    "REPLAY_FILES": "replay",
    "PPO_FLAGS": "train",
    "train_config": "train",
    "join_processes": "train",
    "LAYOUTS_HEADER": "layouts",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# -------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The ``jaxflock`` parser (:mod:`jaxflock.cli.parser`)."""
    from .parser import build

    return build(sys.modules[__name__])


# ---------------------------------------------------------------------- main
def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


#: Set by :func:`entry` (the console script): a failure then ends the process
#: at once, its line the last output (see :func:`_fail`).
_CONSOLE = False


def main(argv=None, interrupted: bool = False) -> int:
    """Run one command; return its exit code (2: a user error, 130: Ctrl-C).

    ``interrupted``: a Ctrl-C came while the console script was importing."""
    deliver_lost_interrupts()
    try:
        if interrupted:
            raise KeyboardInterrupt
        return _run(argv)
    except KeyboardInterrupt:
        return _fail("jaxflock: interrupted", 130)


def _run(argv) -> int:
    # Ctrl-C is held while the parser and the heavy libraries load: an interrupt
    # inside numpy's or jax's import can leave them half-imported and end in an
    # unrelated traceback; held, it is raised cleanly right after
    with deferred_interrupt():
        quiet_cache_warnings()
        parser = build_parser()
        argv = sys.argv[1:] if argv is None else list(argv)
        try:
            args = parser.parse_args(attach_dash_values(parser, argv))
        except SystemExit as stop:  # --help or a bad argument: argparse has printed its line
            return int(stop.code or 0)
        if args.command is None:
            parser.print_help()
            return _fail("jaxflock: error: no command given (see jaxflock --help)", 2)
        quiet_library_logs()
        problem = _jax_problem()
    if problem:
        return _fail(f"jaxflock: error: JAX cannot start here: {problem}", 2)
    try:
        enable_compilation_cache()
        load_user_code(getattr(args, "imports", ()))
        return int(args.func(args) or 0)
    except (CliError, ValueError) as err:
        return _fail(f"jaxflock: error: {_one_line(err)}", 2)
    except BrokenPipeError:  # the reader went away (`jaxflock models | head`): nothing left to say
        _silence_stdout()
        return 0
    except OSError as err:  # a file system fault the checks before could not foresee
        if getattr(err, "filename", None):
            return _fail(f"jaxflock: error: cannot use {err.filename!r}: {err.strerror or err}", 2)
        return _fail(f"jaxflock: error: cannot write the output (standard output?): {err.strerror or err}", 2)
    except MemoryError:
        return _fail("jaxflock: error: out of memory: use fewer --envs, --drones or --obstacles", 2)
    except RuntimeError as err:
        if "initialize backend" not in str(err):
            raise
        return _fail(f"jaxflock: error: JAX cannot start here: {_with_variables(err)}", 2)


def _jax_problem() -> str | None:
    """Import JAX; why that fails, in one line, or None.

    A bad ``JAX_ENABLE_X64`` fails here; a bad ``JAX_PLATFORMS`` fails when the
    backend starts, at the command's first array (not here: a multi-process
    run must join before the backend starts), and is caught in :func:`_run`.
    (A bad ``XLA_FLAGS`` ends the process inside XLA's C++, where nothing can
    catch it.)"""
    try:
        import jax  # noqa: F401  (reads the JAX_* variables; the backend starts later)
    except (RuntimeError, ValueError) as err:
        return _with_variables(err)
    return None


def _with_variables(err: BaseException) -> str:
    names = [k for k in sorted(os.environ) if k.startswith(("JAX_", "XLA_"))]
    return _one_line(err) + (f" (check {', '.join(names)})" if names else "")


def _fail(line: str, code: int) -> int:
    """Print the one line of a failure and return ``code``.

    Under the console script the process then ends at once: orbax's and
    absl's worker threads print tracebacks ("Event loop is closed") and log
    lines while an interpreter shuts down, so descriptor 2 is pointed at
    /dev/null first, the line goes out on a copy of it, and nothing more runs."""
    if not _CONSOLE:
        print(line, file=sys.stderr)
        return code
    try:
        sys.stdout.flush()
    except (OSError, ValueError):
        pass
    try:
        sys.stderr.flush()
        real = os.dup(2)
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 2)
        os.write(real, (line + "\n").encode())
    except (OSError, ValueError):
        pass
    os._exit(code)


def entry(interrupted=()) -> None:
    """The ``jaxflock`` console script (and ``python -m jaxflock``), called by
    :mod:`jaxflock._console` with the interrupts it recorded while importing."""
    import signal

    global _CONSOLE
    _CONSOLE = True
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.exit(main(interrupted=bool(interrupted)))


def _silence_stdout() -> None:
    # Python flushes stdout again at exit and would report the broken pipe there
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
