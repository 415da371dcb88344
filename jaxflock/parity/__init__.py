"""The PyBullet reference environment and the harness that compares it with
the JAX environment."""

from ..runtime import quiet_native_stdout

with quiet_native_stdout((1, 2)):
    import pybullet  # noqa: F401  (its C code prints the build time to stderr on import)

from .bullet_env import BulletFlockEnv  # noqa: E402
from .bullet_paper import BulletPaperEnv  # noqa: E402 (registers the paper's rules)

__all__ = ["BulletFlockEnv", "BulletPaperEnv"]
