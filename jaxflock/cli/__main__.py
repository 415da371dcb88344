"""``python -m jaxflock.cli``: the same command line as ``jaxflock``."""

from .._console import entry

if __name__ == "__main__":  # not when a tool imports every module of the package
    entry()
