"""Adapters to the multi-agent RL ecosystem's interfaces (optional packages:
``pip install -e ".[marl]"``).

- :class:`FlockParallelEnv` (``pettingzoo_env``): one swarm as a
  ``pettingzoo.ParallelEnv``, one agent per member.
- :class:`FlockCentralEnv` (``gymnasium_env``): one swarm as a
  ``gymnasium.Env`` for a per-swarm approach (``central``).
- :class:`FlockVectorEnv` (``gymnasium_env``): E swarms x (N - 1) member slots
  as a ``gymnasium.vector.VectorEnv``, stepped by one jitted, vmapped call.
- :class:`FlockMultiAgentEnv` (``jaxmarl_env``): the JaxMARL interface.
- ``sb3`` (``from jaxflock.interop import sb3``; the ``sb3`` extra):
  Stable-Baselines3's ``VecEnv`` over :class:`FlockVectorEnv` and
  ``from_sb3(model, vecnormalize=None)``, an SB3 policy as a jaxflock policy.

Importing this package imports none of pettingzoo, gymnasium or jaxmarl: a
name loads its module on first use.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "FlockParallelEnv": "pettingzoo_env",
    "FlockCentralEnv": "gymnasium_env",
    "FlockVectorEnv": "gymnasium_env",
    "FlockMultiAgentEnv": "jaxmarl_env",
}
#: The optional packages the adapters need (the ``marl`` extra).
OPTIONAL = ("pettingzoo", "gymnasium", "jaxmarl")


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'jaxflock.interop' has no attribute {name!r}")
    try:
        module = importlib.import_module(f".{_EXPORTS[name]}", __name__)
    except ModuleNotFoundError as err:
        missing = (err.name or "").split(".")[0]
        if missing not in OPTIONAL:
            raise
        raise ImportError(
            f'jaxflock.interop.{name} needs the optional package {missing!r}: pip install -e ".[marl]"'
        ) from None
    value = getattr(module, name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))


__all__ = sorted(_EXPORTS)
