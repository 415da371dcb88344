"""Results: evaluation suites, paired statistics, plots, model selection.

``evaluation`` flies policies over a suite of scenes; ``statistics`` gives
the intervals; ``summary`` and ``evaluation_plots`` report; ``experiment``
trains recipes and selects checkpoints on validation.
"""

from __future__ import annotations

import importlib

_MODULES = {"evaluation", "evaluation_plots", "experiment", "paper", "policy_specs", "statistics", "summary"}


def __getattr__(name: str):
    if name in _MODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | _MODULES)
