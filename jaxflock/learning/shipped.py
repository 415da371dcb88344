"""Trained models shipped inside the package, and loading any policy by name.

A shipped model is an inference checkpoint: ``data/models/<name>/model.json``
(the training configuration, where it came from, how it was selected) and
``data/models/<name>/policy.npz`` (the observation normaliser and the policy
network's parameters, one array per pytree leaf, named by its key path).
No optimiser or environment state: that stays in the training run.

``load("weights_small")`` loads a shipped model; ``load("runs/w")`` a training
run directory or an exported model directory; the CLI's ``--policy`` and
``jaxflock evaluate`` take either.
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np

from .. import checks
from ..sim.rules import Rules
from . import checkpoint
from .network_policy import NetworkPolicy

MODEL_FILE = "model.json"
PARAMS_FILE = "policy.npz"
MODELS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "models")
#: The shipped names: every approach on every training set (SPEC 6).
APPROACH_NAMES = ("weights", "vector1", "vector2", "central", "yawpitch")
SET_NAMES = ("small", "big", "combi")
MODEL_NAMES = tuple(f"{a}_{s}" for a in APPROACH_NAMES for s in SET_NAMES)
#: Models beyond the paper's tables (closer flocks, docs/formation.md), shipped after them.
BEYOND_PAPER = ("hybrid_small",)
SHIPPED_NAMES = MODEL_NAMES + BEYOND_PAPER


def shipped_models(models_dir: str = MODELS_DIR) -> list[str]:
    """Names of the models present in ``models_dir``, in table order."""
    if not os.path.isdir(models_dir):
        return []
    present = {n for n in os.listdir(models_dir) if is_model_dir(os.path.join(models_dir, n))}
    return [n for n in SHIPPED_NAMES if n in present] + sorted(present - set(SHIPPED_NAMES))


def is_model_dir(path: str) -> bool:
    return os.path.isfile(os.path.join(path, MODEL_FILE)) and os.path.isfile(os.path.join(path, PARAMS_FILE))


def _flat(tree) -> dict[str, np.ndarray]:
    leaves, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in leaves}


def export(policy: NetworkPolicy, config: dict, out_dir: str, meta: dict | None = None) -> str:
    """Write ``policy`` (with its run ``config``) as an inference checkpoint
    in ``out_dir``; ``meta`` (selection, provenance) goes into model.json."""
    from ..outputs import atomic_path, write_json

    os.makedirs(out_dir, exist_ok=True)
    arrays = _flat({"normalizer": jax.device_get(policy.normalizer), "policy": jax.device_get(policy.policy_params)})
    with atomic_path(os.path.join(out_dir, PARAMS_FILE)) as tmp:
        with open(tmp, "wb") as fh:  # np.savez on a name would append .npz to the temporary name
            np.savez_compressed(fh, **arrays)
    write_json(os.path.join(out_dir, MODEL_FILE), {"config": config, **(meta or {})})
    return out_dir


def read_meta(path: str) -> dict:
    """model.json of an exported model directory."""
    where = os.path.join(path, MODEL_FILE)
    try:
        with open(where) as fh:
            data = json.load(fh)
    except (OSError, ValueError) as err:
        raise checkpoint.CheckpointError(f"model file {where!r} is unreadable ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("config"), dict):
        raise checkpoint.CheckpointError(f"model file {where!r} holds no run configuration")
    return data


def load_model_dir(path: str, approach=None, deterministic: bool = True, network_factory=None) -> NetworkPolicy:
    """The policy of an exported model directory (``model.json`` + ``policy.npz``)."""
    config = read_meta(path)["config"]
    spec = checkpoint.resolve_approach(config, approach, where=f"model {path!r}")
    try:
        network = checkpoint.network_of(config, network_factory, where=f"model {path!r}")
    except KeyError as err:
        raise checkpoint.CheckpointError(f"model {path!r} has an unusable configuration (no {err})") from None
    try:
        target = checkpoint._policy_target(config, spec, network)
    except (KeyError, TypeError, ValueError) as err:
        raise checkpoint.CheckpointError(f"model {path!r} has an unusable configuration ({err})") from None
    where = os.path.join(path, PARAMS_FILE)
    try:
        with np.load(where) as data:
            stored = {k: data[k] for k in data.files}
    except Exception as err:  # a truncated or foreign file: OSError, BadZipFile, ValueError, EOFError, ...
        raise checkpoint.CheckpointError(
            f"model parameters {where!r} are unreadable ({type(err).__name__}: {err})"
        ) from None
    leaves, treedef = jax.tree_util.tree_flatten_with_path(target)
    values = []
    for p, like in leaves:
        name = jax.tree_util.keystr(p)
        if name not in stored or stored[name].shape != np.shape(like):
            raise checkpoint.CheckpointError(
                f"model parameters {where!r} do not match its configuration (array {name} missing or of another shape)"
            )
        values.append(jax.numpy.asarray(stored[name]))
    restored = jax.tree_util.tree_unflatten(treedef, values)
    return checkpoint.policy_of(config, restored, spec, network, deterministic, f"model {path!r}")


def trained_rules(spec: str, models_dir: str = MODELS_DIR) -> str | None:
    """The name of the rule set a trained policy was trained under (a model
    directory, a shipped name or a run directory), or None if ``spec`` is not
    one or its record is unreadable (loading it then says why)."""
    text = str(spec)
    try:
        if os.path.isdir(text) and not is_model_dir(text):
            with open(os.path.join(text, "config.json")) as fh:
                config = json.load(fh)
        else:
            path = text if os.path.isdir(text) else os.path.join(models_dir, text)
            config = read_meta(path)["config"] if is_model_dir(path) else None
    except (OSError, ValueError, checkpoint.CheckpointError):
        return None
    if not isinstance(config, dict):
        return None
    try:  # a record whose rules do not parse is not one to quote
        return Rules.from_record(config.get("rules")).name
    except ValueError:
        return None


def load(
    spec: str, approach=None, deterministic: bool = True, models_dir: str = MODELS_DIR, network_factory=None
) -> NetworkPolicy:
    """A trained policy: a shipped model's name (``weights_small``), an
    exported model directory, or a ``jaxflock train`` run directory.

    ``approach`` (an Approach value, or a name to check) is needed for a policy
    of an approach that is not registered, ``network_factory`` for one trained
    with a factory other than jaxflock's MLP.

    Raises:
      ValueError: naming ``spec`` when it is none of these.
    """
    checks.boolean("deterministic", deterministic)
    text = str(spec)
    if os.path.isdir(text):
        if is_model_dir(text):
            return load_model_dir(text, approach, deterministic, network_factory)
        return checkpoint.load_policy(
            text, approach=approach, deterministic=deterministic, network_factory=network_factory
        )
    if is_model_dir(os.path.join(models_dir, text)) and os.sep not in text:
        return load_model_dir(os.path.join(models_dir, text), approach, deterministic, network_factory)
    names = shipped_models(models_dir)
    known = f"shipped models: {', '.join(names)}" if names else "no models are shipped in this install"
    bare = text.rstrip("/" + os.sep)
    if bare != text and bare in names:
        # a trailing '/' asks for a directory; there is none, but the shipped model has the name
        known = f"the shipped model is {bare!r}, without the '/'"
    raise ValueError(f"no trained policy {text!r}: not a run directory, a model directory or a shipped model ({known})")
