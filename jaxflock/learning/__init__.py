"""Learning: the per-drone RL environment, training sets, PPO, checkpoints and
the brax adapter for the centralised approach."""

import importlib

from ..runtime import quiet_mujoco_import

quiet_mujoco_import()  # before anything here imports brax

#: The front door: ``from jaxflock.learning import PPOConfig, MLPNetworks, train``.
#: Each name loads its module on first use.
_EXPORTS = {
    "PPOConfig": "config",
    "config_json": "config",
    "MLPNetworks": "networks",
    "make_networks": "networks",
    "train": "run",
    "make_train": "ppo",
    "TensorBoardLog": "logs",
    "register_reward": "rewards",
    "register_truncation": "rewards",
    "spec5_reward": "rewards",
    "spec5_truncation": "rewards",
    "comfort_reward": "rewards",
    "NetworkPolicy": "network_policy",
    "load": "shipped",
    "shipped_models": "shipped",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))


__all__ = sorted(_EXPORTS)
