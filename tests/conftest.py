import os

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")  # see jaxflock.runtime.quiet_cache_warnings

import numpy as np
import pytest

from jaxflock.runtime import enable_compilation_cache

# Compiled programs are reused across test runs (and across CI steps).
enable_compilation_cache(
    os.environ.get("JAXFLOCK_CACHE_DIR") or os.path.join(os.path.dirname(__file__), "..", ".jax_cache")
)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
