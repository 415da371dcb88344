"""The world and its physics: scenes, leader paths, the step of one swarm.

Scenes and paths (``scene``, ``paths``, ``autopilot``), neighbour search and
perception (``broadphase``, ``neighbours``, ``perception``), the five
principle vectors (``principles``), rule sets and contacts (``rules``,
``contacts``), the synchronous and sequential updates (``dynamics``,
``sequential``, ``update``), the arrays of one run (``params``) and per-step
metrics (``metrics``). Imports flow down only, to ``jaxflock.native`` and the
base modules.
"""

from __future__ import annotations

import importlib

_MODULES = {
    "autopilot",
    "broadphase",
    "contacts",
    "dynamics",
    "memory",
    "metrics",
    "neighbours",
    "params",
    "paths",
    "perception",
    "principles",
    "rules",
    "scene",
    "sequential",
    "update",
}


def __getattr__(name: str):
    if name in _MODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | _MODULES)
