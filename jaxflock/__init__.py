"""jaxflock: a vectorised JAX simulator for leader-based 3-D drone flocking.

Quick start::

    import jaxflock
    scene = jaxflock.Scene.reference(obstacles=750)
    env = jaxflock.FlockEnv(scene, path="test")
    run = env.rollout(jaxflock.BoidsPolicy.option(4))
    print(run.per_env()[0])

Importing the package imports nothing heavy: the names below load their
module on first use, so ``import jaxflock`` starts no XLA backend and leaves
the environment (``os.environ``) as it was, and the command line can set up
logging before JAX is first imported.
"""

from __future__ import annotations

import sys

# Launched as the command line (``python -m jaxflock``, whose argv[0] is "-m" while the
# package is found, or the ``jaxflock`` script): record Ctrl-C from here on, before any
# import below, so an interrupt ends in one line; a library import leaves SIGINT alone.
if sys.argv[:1] == ["-m"] or sys.argv[0].endswith(("/jaxflock", "\\jaxflock", "jaxflock.exe")):
    from . import _console  # noqa: F401

import importlib  # noqa: E402

from . import runtime  # noqa: E402, F401  (light, no JAX: notes whether the user chose XLA's log level before jax sets one)

__version__ = "0.1.0"

_EXPORTS = {
    "Approach": "task.approaches",
    "Feature": "task.approaches",
    "BOIDS_OPTIONS": "task.policies",
    "BoidsPolicy": "task.policies",
    "EnvParams": "sim.dynamics",
    "SwarmState": "sim.dynamics",
    "FlockEnv": "task.env",
    "Rollout": "sim.metrics",
    "build_params": "sim.params",
    "LeaderPath": "sim.paths",
    "load_path": "sim.paths",
    "Scene": "sim.scene",
    "WorldConfig": "sim.scene",
    "Rules": "sim.rules",
    "Suite": "results.evaluation",
    "evaluate": "results.evaluation",
}
# the layers, bottom up: base modules (checks, runtime, outputs, viz) -> native -> sim -> task
# -> learning -> results -> parity, interop -> cli (tests/test_imports.py holds the order)
_SUBMODULES = {
    "checks",
    "cli",
    "interop",
    "learning",
    "native",
    "outputs",
    "parity",
    "results",
    "runtime",
    "sim",
    "task",
    "viz",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'jaxflock' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS) | _SUBMODULES)


def load_policy(name_or_dir: str, approach=None, deterministic: bool = True, network_factory=None):
    """A trained policy: a shipped model's name (``"weights_small"``; the list:
    :func:`shipped_models`), an exported model directory or a ``jaxflock
    train`` run directory (its latest checkpoint). Works in ``FlockEnv`` and
    in the PyBullet harness. A policy of your own approach needs its value
    (``approach=``) unless it is registered; one of your own network factory
    needs the factory (``network_factory=``)."""
    from .learning.shipped import load

    return load(name_or_dir, approach=approach, deterministic=deterministic, network_factory=network_factory)


def register_approach(approach, replace: bool = False):
    """Give an :class:`~jaxflock.task.approaches.Approach` value a command-line
    handle (its name); see :func:`jaxflock.task.approaches.register_approach`."""
    from .task.approaches import register_approach as register

    return register(approach, replace=replace)


def approach(name: str):
    """The registered :class:`~jaxflock.task.approaches.Approach` of ``name``
    (a shipped one, ``"vector1"``, or one given a handle by
    :func:`register_approach`); a ValueError names the known ones."""
    from .task.approaches import get

    if not isinstance(name, str):
        raise ValueError(f"approach() takes a registered name, got {type(name).__name__}")
    return get(name)


def shipped_models() -> list[str]:
    """Names of the trained models shipped in this install."""
    from .learning.shipped import shipped_models as names

    return names()


__all__ = sorted(_EXPORTS) + ["approach", "load_policy", "register_approach", "shipped_models"]
