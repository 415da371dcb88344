"""The task a policy flies: approaches, policies, the formation rule, the vectorised env.

An approach (``approaches``) is an observation and a steering rule; a policy
(``policies``) maps a swarm's snapshot to member directions; ``formation`` is
the six-gain hand rule; ``env`` is :class:`FlockEnv`, the one place that
vmaps the step over environments and rolls episodes out.
"""

from __future__ import annotations

import importlib

_MODULES = {"approach", "approaches", "env", "formation", "nearest", "policies"}


def __getattr__(name: str):
    if name in _MODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | _MODULES)
