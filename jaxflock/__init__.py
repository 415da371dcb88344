"""jaxflock: a vectorised JAX simulator for leader-based 3-D drone flocking.

Quick start::

    import jaxflock
    scene = jaxflock.Scene.reference(obstacles=750)
    env = jaxflock.FlockEnv(scene, path="test")
    run = env.rollout(jaxflock.BoidsPolicy.option(4))
    print(run.per_env()[0])
"""

from .dynamics import EnvParams, SwarmState
from .env import FlockEnv, Rollout, build_params
from .paths import LeaderPath, load_path
from .policies import BOIDS_OPTIONS, BoidsPolicy
from .scene import Scene, WorldConfig

__version__ = "0.1.0"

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
]
