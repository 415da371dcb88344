"""The PyBullet reference environment and the harness that compares it with
the JAX environment."""

from .bullet_env import BulletFlockEnv

__all__ = ["BulletFlockEnv"]
