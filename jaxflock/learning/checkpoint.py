"""Checkpoints with orbax: everything to resume training exactly, and the
trained policy on its own.

A run directory holds ``checkpoints/<iteration>/`` with three items:

- ``config``: the run's configuration (JSON), with ``trainer`` ("jaxflock"
  or "brax"), ``approach``, ``obs_size`` and ``action_size``;
- ``policy``: the observation normaliser and the policy network's parameters;
- ``train_state`` (jaxflock trainer only): parameters, normaliser, optimiser
  state, environment state, step counters and the RNG key.
"""

from __future__ import annotations

import os

import jax
import orbax.checkpoint as ocp
from brax.training.acme import running_statistics, specs

from .. import approaches

CHECKPOINT_DIR = "checkpoints"


def checkpoint_dir(run_or_checkpoints: str) -> str:
    """The ``checkpoints`` directory of a run directory (or the path itself)."""
    path = os.path.abspath(run_or_checkpoints)
    if os.path.isdir(os.path.join(path, CHECKPOINT_DIR)):
        return os.path.join(path, CHECKPOINT_DIR)
    return path


def manager(run_dir: str, max_to_keep: int = 3) -> ocp.CheckpointManager:
    """A manager writing to ``run_dir/checkpoints``."""
    return ocp.CheckpointManager(os.path.join(os.path.abspath(run_dir), CHECKPOINT_DIR),
                                 options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True))


def save(directory: str, step: int, config: dict, normalizer, policy_params, train_state=None,
         mgr: ocp.CheckpointManager | None = None) -> str:
    """Write one checkpoint; returns its directory."""
    own = mgr is None
    mgr = mgr or manager(directory)
    items = {"config": ocp.args.JsonSave(config),
             "policy": ocp.args.StandardSave({"normalizer": normalizer, "policy": policy_params})}
    if train_state is not None:
        items["train_state"] = ocp.args.StandardSave(train_state)
    mgr.save(int(step), args=ocp.args.Composite(**items), force=True)
    mgr.wait_until_finished()
    if own:
        mgr.close()
    return os.path.join(os.path.abspath(directory), CHECKPOINT_DIR, str(int(step)))


def _latest(directory: str) -> tuple[ocp.CheckpointManager, int]:
    path = checkpoint_dir(directory)
    if not os.path.isdir(path):
        raise ValueError(f"no checkpoints at {directory!r} (expected a run directory from jaxflock train)")
    mgr = ocp.CheckpointManager(path)
    step = mgr.latest_step()
    if step is None:
        raise ValueError(f"no checkpoints at {directory!r} (expected a run directory from jaxflock train)")
    return mgr, step


def load_config(directory: str) -> tuple[dict, int]:
    mgr, step = _latest(directory)
    config = mgr.restore(step, args=ocp.args.Composite(config=ocp.args.JsonRestore())).config
    mgr.close()
    return config, step


def _policy_target(config: dict):
    from .ppo import make_networks

    spec = approaches.get(config["approach"])
    nets = make_networks(spec.name, tuple(config["policy_hidden_layer_sizes"]),
                         tuple(config["value_hidden_layer_sizes"]))
    return {"normalizer": running_statistics.init_state(specs.Array((spec.obs_size,), jax.numpy.float32)),
            "policy": nets.policy_network.init(jax.random.PRNGKey(0))}


def check_compatible(config: dict, expect_approach: str | None = None, where: str = "checkpoint"):
    """Raise a clear error for a checkpoint of another approach or observation size."""
    name = config.get("approach")
    if name not in approaches.APPROACHES:
        raise ValueError(f"{where} is for unknown approach {name!r}")
    spec = approaches.get(name)
    if expect_approach is not None and expect_approach != name:
        raise ValueError(f"{where} holds a {name!r} policy, not {expect_approach!r}")
    if config.get("obs_size") != spec.obs_size or config.get("action_size") != spec.action_size:
        raise ValueError(f"{where} has observation size {config.get('obs_size')} and action size "
                         f"{config.get('action_size')}, but approach {name!r} now has {spec.obs_size} and "
                         f"{spec.action_size}: it was trained on another observation layout")


def load_policy(directory: str, approach: str | None = None, deterministic: bool = True):
    """The trained policy of a run directory (its latest checkpoint).

    Returns a :class:`~jaxflock.learning.policy.NetworkPolicy`, usable in
    ``FlockEnv.rollout`` and in the PyBullet harness.

    Raises:
      ValueError: no checkpoint there, or one of another approach (when
        ``approach`` is given) or of another observation size.
    """
    from .policy import NetworkPolicy

    config, step = load_config(directory)
    check_compatible(config, approach, where=f"checkpoint {directory!r}")
    mgr, step = _latest(directory)
    restored = mgr.restore(step, args=ocp.args.Composite(policy=ocp.args.StandardRestore(_policy_target(config))))
    mgr.close()
    return NetworkPolicy(normalizer=restored.policy["normalizer"], policy_params=restored.policy["policy"],
                         approach=config["approach"], policy_hidden=tuple(config["policy_hidden_layer_sizes"]),
                         value_hidden=tuple(config["value_hidden_layer_sizes"]), deterministic=deterministic)


def restore_train_state(directory: str, target):
    """The full training state of the latest checkpoint, shaped like ``target``."""
    mgr, step = _latest(directory)
    restored = mgr.restore(step, args=ocp.args.Composite(train_state=ocp.args.StandardRestore(target)))
    mgr.close()
    return restored.train_state
