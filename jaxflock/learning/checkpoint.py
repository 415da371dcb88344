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
import shutil
import warnings

import jax
import numpy as np
import orbax.checkpoint as ocp
from brax.training.acme import running_statistics, specs
from brax.training.types import UInt64

from ..runtime import deferred_interrupt, worker_threads_muted
from ..task import approaches
from .network_policy import NetworkPolicy
from .networks import MLPNetworks, factory_name, make_networks, recorded_mlp

CHECKPOINT_DIR = "checkpoints"


def checkpoint_dir(run_or_checkpoints: str) -> str:
    """The ``checkpoints`` directory of a run directory (or the path itself)."""
    path = os.path.abspath(run_or_checkpoints)
    if os.path.isdir(os.path.join(path, CHECKPOINT_DIR)):
        return os.path.join(path, CHECKPOINT_DIR)
    return path


def manager(run_dir: str, max_to_keep: int = 3) -> ocp.CheckpointManager:
    """A manager writing to ``run_dir/checkpoints``."""
    return ocp.CheckpointManager(
        os.path.join(os.path.abspath(run_dir), CHECKPOINT_DIR),
        options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
    )


def _numpy(tree):
    """``tree`` for orbax in a multi-process run: numpy leaves, except brax's
    UInt64 counters, whose constructor (orbax rebuilds the tree) turns numpy
    into process-local jax arrays that orbax refuses; those become global
    replicated arrays, built from this process's copy without communication."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    replicated = NamedSharding(Mesh(np.asarray(jax.devices()), ("all",)), PartitionSpec())

    def global_copy(x):
        x = np.asarray(x)
        return jax.make_array_from_single_device_arrays(
            x.shape, replicated, [jax.device_put(x, d) for d in jax.local_devices()]
        )

    def one(x):
        if isinstance(x, UInt64):
            return UInt64(hi=global_copy(x.hi), lo=global_copy(x.lo))
        return x if x is None else np.asarray(x)

    return jax.tree_util.tree_map(one, tree, is_leaf=lambda x: isinstance(x, UInt64))


def save(
    directory: str,
    step: int,
    config: dict,
    normalizer,
    policy_params,
    train_state=None,
    mgr: ocp.CheckpointManager | None = None,
) -> str:
    """Write one checkpoint; returns its directory."""
    own = mgr is None
    mgr = mgr or manager(directory)
    if jax.process_count() > 1:  # every process calls this (orbax's save is collective); process 0 writes
        normalizer, policy_params, train_state = _numpy((normalizer, policy_params, train_state))
    items = {
        "config": ocp.args.JsonSave(config),
        "policy": ocp.args.StandardSave({"normalizer": normalizer, "policy": policy_params}),
    }
    if train_state is not None:
        items["train_state"] = ocp.args.StandardSave(train_state)
    # Ctrl-C waits for the save: an interrupted save leaves orbax's threads
    # writing into a closed interpreter (pages of tracebacks, a stale temp dir)
    with deferred_interrupt():
        mgr.save(int(step), args=ocp.args.Composite(**items), force=True)
        mgr.wait_until_finished()
        if own:
            mgr.close()
    return os.path.join(os.path.abspath(directory), CHECKPOINT_DIR, str(int(step)))


def has_checkpoint(run_dir: str) -> bool:
    """Whether ``run_dir`` holds at least one finished checkpoint."""
    path = os.path.join(os.path.abspath(run_dir), CHECKPOINT_DIR)
    return os.path.isdir(path) and any(n.isdigit() for n in os.listdir(path))


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, corrupted or of another run (the message names it)."""


def remove_partial_saves(directory: str) -> list[str]:
    """Delete the temporary directories an interrupted save left in
    ``directory/checkpoints``; returns what was removed."""
    path = checkpoint_dir(directory)
    removed = []
    if os.path.isdir(path):
        for name in os.listdir(path):
            if ".orbax-checkpoint-tmp" in name:
                shutil.rmtree(os.path.join(path, name), ignore_errors=True)
                removed.append(name)
    return removed


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0][:200]}" if text else type(err).__name__


def _checkpoints_of(directory: str) -> str:
    one = _one_checkpoint(directory)
    return one[0] if one else checkpoint_dir(directory)


def _one_checkpoint(directory: str) -> tuple[str, int] | None:
    """``RUN/checkpoints/13`` -> (``RUN/checkpoints``, 13); None for anything else."""
    path = os.path.abspath(directory)
    parent, name = os.path.split(path)
    if name.isdigit() and os.path.basename(parent) == CHECKPOINT_DIR and os.path.isdir(path):
        return parent, int(name)
    return None


def _latest(directory: str) -> tuple[ocp.CheckpointManager, int]:
    """The manager of ``directory``'s checkpoints and its latest step (or, for
    one checkpoint's directory ``RUN/checkpoints/13``, that step)."""
    one = _one_checkpoint(directory)
    if one is not None:
        try:
            mgr = ocp.CheckpointManager(one[0])
        except Exception as err:
            raise CheckpointError(f"checkpoints at {one[0]!r} are unreadable ({_first_line(err)})") from None
        return mgr, one[1]
    path = checkpoint_dir(directory)
    if not os.path.isdir(path):
        raise CheckpointError(f"no checkpoints at {directory!r} (expected a run directory from jaxflock train)")
    try:
        mgr = ocp.CheckpointManager(path)
        step = mgr.latest_step()
    except Exception as err:  # orbax raises many kinds; all mean the same to a user
        raise CheckpointError(f"checkpoints at {path!r} are unreadable ({_first_line(err)})") from None
    if step is None:
        raise CheckpointError(f"no checkpoints at {directory!r} (expected a run directory from jaxflock train)")
    return mgr, step


def _restore(directory: str, item: str, restore_args):
    """Restore one item of the latest checkpoint, or a CheckpointError naming it."""
    mgr, step = _latest(directory)
    where = os.path.join(str(mgr.directory), str(step), item)
    try:
        with warnings.catch_warnings(), worker_threads_muted():
            warnings.simplefilter("ignore")  # orbax warns about sharding metadata on CPU
            return getattr(mgr.restore(step, args=ocp.args.Composite(**{item: restore_args})), item), step
    except Exception as err:
        raise CheckpointError(
            f"checkpoint {where!r} is corrupted or does not match this run ({_first_line(err)})"
        ) from None
    finally:
        mgr.close()


def load_config(directory: str) -> tuple[dict, int]:
    config, step = _restore(directory, "config", ocp.args.JsonRestore())
    if not isinstance(config, dict) or "approach" not in config:
        where = os.path.join(_checkpoints_of(directory), str(step), "config")
        raise CheckpointError(f"checkpoint {where!r} holds no jaxflock run configuration")
    return config, step


def resolve_approach(config: dict, approach=None, where: str = "checkpoint"):
    """The approach a saved run was trained with, checked against ``approach``
    (a value, a registered name, or None: the registry's value of the saved
    name). One line names any mismatch."""
    name = config.get("approach")
    if approach is None:
        if name not in approaches.APPROACHES:
            raise ValueError(
                f"{where} is for approach {name!r}, which is not registered: pass its Approach value "
                "(approach=...) or register it with jaxflock.register_approach (on the command line: "
                "--import FILE, the file that registers it)"
            )
        spec = approaches.get(name)
    else:
        spec = approaches.get(approach)
        if spec.name != name:
            raise ValueError(f"{where} holds a {name!r} policy, not {spec.name!r}")
    if config.get("obs_size") != spec.obs_size or config.get("action_size") != spec.action_size:
        raise ValueError(
            f"{where} has observation size {config.get('obs_size')} and action size "
            f"{config.get('action_size')}, but approach {name!r} now has {spec.obs_size} and "
            f"{spec.action_size}: it was trained on another observation layout"
        )
    return spec


def check_compatible(config: dict, expect_approach=None, where: str = "checkpoint"):
    """Raise a clear error for a checkpoint of another approach or observation size."""
    resolve_approach(config, expect_approach, where)


def _describe(net) -> str:
    if isinstance(net, MLPNetworks):
        return f"MLPNetworks({net.policy_hidden}, {net.value_hidden}, {net.activation!r}, {net.parametrisation!r})"
    return repr(net)


def network_of(config: dict, network_factory=None, where: str = "checkpoint"):
    """The network factory of a saved run, rebuilt from its record (an
    :class:`MLPNetworks` of its sizes and activation) or, for a user's
    factory the run recorded by name, the one given, which must carry that
    name. A factory other than the recorded one is refused in one line."""
    recorded = config.get("network")
    mlp = recorded_mlp(recorded, config["policy_hidden_layer_sizes"], config["value_hidden_layer_sizes"])
    if mlp is not None:
        if network_factory is not None and network_factory != mlp:
            raise ValueError(
                f"{where} was trained with {_describe(mlp)}; network_factory={_describe(network_factory)} is "
                "another network: leave it out (the run's record rebuilds it)"
            )
        return mlp
    if network_factory is None:
        raise ValueError(f"{where} was trained with network factory {recorded!r}: pass it (network_factory=...)")
    given = factory_name(network_factory)
    if given != recorded:
        raise ValueError(f"{where} was trained with network factory {recorded!r}, not {given!r}")
    return network_factory


def _policy_target(config: dict, spec=None, network=None):
    spec = spec or approaches.get(config["approach"])
    nets = make_networks(spec, network or network_of(config))
    return {
        "normalizer": running_statistics.init_state(specs.Array((spec.obs_size,), jax.numpy.float32)),
        "policy": nets.policy_network.init(jax.random.PRNGKey(0)),
    }


def check_finite(tree, where: str) -> None:
    """Refuse arrays holding NaN or infinity (a diverged run, a damaged file):
    such a policy would fly NaN directions without a word."""
    for p, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        arr = np.asarray(leaf)
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            raise CheckpointError(f"{where} holds non-finite parameters (array {jax.tree_util.keystr(p)})")


def policy_of(
    config: dict, restored: dict, spec, network, deterministic: bool, where: str = "checkpoint"
) -> NetworkPolicy:
    """A :class:`NetworkPolicy` from a saved configuration and its restored arrays."""
    check_finite(restored, where)
    return NetworkPolicy(
        normalizer=restored["normalizer"],
        policy_params=restored["policy"],
        approach=spec,
        policy_hidden=tuple(config["policy_hidden_layer_sizes"]),
        value_hidden=tuple(config["value_hidden_layer_sizes"]),
        deterministic=deterministic,
        network=network,
    )


def load_policy(directory: str, approach=None, deterministic: bool = True, network_factory=None):
    """The trained policy of a run directory (its latest checkpoint).

    Returns a :class:`~jaxflock.learning.network_policy.NetworkPolicy`, usable in
    ``FlockEnv.rollout`` and in the PyBullet harness.

    Args:
      approach: the Approach value it steers (needed for one that is not
        registered), or a name to check; default: the saved name's.
      network_factory: the factory it was trained with, if not jaxflock's MLP.

    Raises:
      ValueError: no checkpoint there, or one of another approach (when
        ``approach`` is given) or of another observation size.
    """
    config, step = load_config(directory)
    where = f"checkpoint {directory!r}"
    spec = resolve_approach(config, approach, where=where)
    try:
        network = network_of(config, network_factory, where)
    except KeyError as err:
        raise CheckpointError(f"checkpoint {directory!r} has an unusable configuration (no {err})") from None
    try:
        target = _policy_target(config, spec, network)
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {directory!r} has an unusable configuration ({_first_line(err)})") from None
    restored, _ = _restore(directory, "policy", ocp.args.StandardRestore(target))
    _check_shapes(restored, target, os.path.join(_checkpoints_of(directory), str(step), "policy"))
    return policy_of(config, restored, spec, network, deterministic, where)


def _check_shapes(restored, target, where: str) -> None:
    got = [getattr(x, "shape", None) for x in jax.tree_util.tree_leaves(restored)]
    want = [getattr(x, "shape", None) for x in jax.tree_util.tree_leaves(target)]
    if got != want:
        raise CheckpointError(f"checkpoint {where!r} does not match its configuration: array shapes differ")


def restore_train_state(directory: str, target):
    """The full training state of the latest checkpoint, shaped like ``target``."""
    state, step = _restore(directory, "train_state", ocp.args.StandardRestore(target))
    _check_shapes(state, target, os.path.join(checkpoint_dir(directory), str(step), "train_state"))
    return state
