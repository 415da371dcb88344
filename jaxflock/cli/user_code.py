"""``--import FILE_OR_MODULE``: run a user's code before a command resolves
names, so that what it registers (``jaxflock.register_approach``,
``register_reward``, ...) is a command-line handle.

A ``.py`` path (or any existing file) is run as a module of its own, named
after the file; anything else is imported as a module by its dotted name,
from the current directory or the installed packages.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys

from .args import CliError

IMPORT_HELP = (
    "a Python file or module to run first, e.g. one that calls jaxflock.register_approach "
    "(repeatable; its names become command-line handles)"
)


def add_import_arg(parser) -> None:
    parser.add_argument(
        "--import", dest="imports", action="append", default=[], metavar="FILE_OR_MODULE", help=IMPORT_HELP
    )


def _module_name(path: str) -> str:
    stem = os.path.splitext(os.path.basename(path))[0]
    safe = "".join(c if c.isalnum() or c == "_" else "_" for c in stem) or "user_code"
    return f"jaxflock_user_{safe}"


def load(imports) -> list[str]:
    """Run each of ``imports`` in order; return the module names. A missing
    file or module, or an error inside the user's code, is one CliError line
    naming it."""
    loaded = []
    for item in imports:
        if not isinstance(item, str) or not item.strip():
            raise CliError(f"--import needs a file or module name, got {item!r}")
        is_file = item.endswith(".py") or os.path.sep in item or os.path.isfile(item)
        try:
            if is_file:
                if not os.path.isfile(item):
                    raise CliError(f"--import {item}: no such file")
                name = _module_name(item)
                spec = importlib.util.spec_from_file_location(name, os.path.abspath(item))
                if spec is None or spec.loader is None:
                    raise CliError(f"--import {item}: not a Python file")
                module = importlib.util.module_from_spec(spec)
                sys.modules[name] = module
                spec.loader.exec_module(module)
            else:
                if os.getcwd() not in sys.path and "" not in sys.path:
                    sys.path.insert(0, os.getcwd())  # `--import mymod` finds ./mymod.py, as `python -m` would
                name = importlib.import_module(item).__name__
        except CliError:
            raise
        except ModuleNotFoundError as err:
            if not is_file and err.name == item.split(".")[0]:
                raise CliError(f"--import {item}: no module named {item!r} (give a .py path or an importable module)")
            raise CliError(f"--import {item} failed: {type(err).__name__}: {err}") from None
        except SystemExit as stop:
            raise CliError(f"--import {item} called exit({stop.code})") from None
        except Exception as err:  # the user's code: its error in one line, named
            raise CliError(f"--import {item} failed: {type(err).__name__}: {' '.join(str(err).split())}") from None
        loaded.append(name)
    return loaded
