"""jaxflock: a vectorised JAX simulator for leader-based 3-D drone flocking.

Quick start::

    import jaxflock
    scene = jaxflock.Scene.reference(obstacles=750)
    env = jaxflock.FlockEnv(scene, path="test")
    run = env.rollout(jaxflock.BoidsPolicy.option(4))
    print(run.per_env()[0])
"""

from .runtime import quiet_cache_warnings

quiet_cache_warnings()  # before jax is first imported; see its docstring

from .dynamics import EnvParams, SwarmState  # noqa: E402
from .env import FlockEnv, Rollout, build_params  # noqa: E402
from .paths import LeaderPath, load_path  # noqa: E402
from .policies import BOIDS_OPTIONS, BoidsPolicy  # noqa: E402
from .scene import Scene, WorldConfig  # noqa: E402

__version__ = "0.1.0"


def load_policy(run_dir: str, approach: str | None = None, deterministic: bool = True):
    """The trained policy of a ``jaxflock train`` run directory (see
    :func:`jaxflock.learning.checkpoint.load_policy`); works in ``FlockEnv``
    and in the PyBullet harness."""
    from .learning.checkpoint import load_policy as load

    return load(run_dir, approach=approach, deterministic=deterministic)


__all__ = [
    "BOIDS_OPTIONS",
    "BoidsPolicy",
    "EnvParams",
    "FlockEnv",
    "LeaderPath",
    "Rollout",
    "Scene",
    "SwarmState",
    "WorldConfig",
    "build_params",
    "load_path",
    "load_policy",
]
