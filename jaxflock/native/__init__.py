"""The optional native code: CPU kernels behind one hook.

``kernels`` is the hook every caller goes through; ``step_kernel`` and
``mlp_kernel`` are the XLA FFI custom calls, built on first use by ``build``
with the machine's C++ compiler. This layer imports nothing of jaxflock's
above it: the JAX code each kernel replaces is passed in.
"""

from __future__ import annotations

import importlib

_MODULES = {"build", "kernels", "mlp_kernel", "step_kernel"}


def __getattr__(name: str):
    if name in _MODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | _MODULES)
