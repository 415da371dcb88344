"""Training sets of SPEC 6: which scenes and paths the environments of a
training batch fly.

``small`` = {0, 250, 500} obstacles, ``big`` = {1000, 1250, 1500}, ``combi`` =
{0, 250, ..., 1500}, each with the three training paths. Every environment
slot of a batch draws its obstacle count and path from the set (seeded), and
keeps them for the whole run; resets then vary the start along the path.
Fields are the reference layouts by default (as in the paper), or random
fields cleared around the slot's path.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from ..sim.dynamics import EnvParams
from ..sim.params import build_params
from ..sim.paths import TRAIN_PATHS, LeaderPath
from ..sim.rules import DEFAULT, Rules
from ..sim.scene import Scene

TRAINING_SETS = {"small": (0, 250, 500), "big": (1000, 1250, 1500), "combi": (0, 250, 500, 750, 1000, 1250, 1500)}


@dataclasses.dataclass(frozen=True)
class SlotPlan:
    """What each environment slot flies: obstacle counts and path names, [E]."""

    obstacles: tuple[int, ...]
    paths: tuple[str, ...]
    random_fields: bool
    seed: int


def plan_slots(
    set_name: str, num_envs: int, seed: int, random_fields: bool = False, paths: tuple[str, ...] = TRAIN_PATHS
) -> SlotPlan:
    """Draw every slot's obstacle count and path from the set.

    The draw is stratified: the (count, path) pairs are repeated to fill the
    batch and then shuffled, so a batch covers the set evenly.
    """
    if set_name not in TRAINING_SETS:
        raise ValueError(f"unknown training set {set_name!r}: use one of {', '.join(TRAINING_SETS)}")
    pairs = [(m, p) for m in TRAINING_SETS[set_name] for p in paths]
    rng = np.random.default_rng(seed)
    order = np.concatenate([rng.permutation(len(pairs)) for _ in range(-(-num_envs // len(pairs)))])[:num_envs]
    return SlotPlan(tuple(pairs[k][0] for k in order), tuple(pairs[k][1] for k in order), random_fields, seed)


def build_slot_params(
    plan: SlotPlan,
    n_drones: int = 30,
    cell_size: float | None = None,
    step_kernel: bool = False,
    rules: Rules = DEFAULT,
) -> EnvParams:
    """Stacked [E, ...] parameters for the slots of a plan (stepped by the CPU
    step kernel where it applies, if ``step_kernel``)."""
    scenes, paths = slot_scenes(plan, n_drones)
    kwargs = {} if cell_size is None else {"cell_size": cell_size}
    return build_params(scenes, paths, step_kernel=step_kernel, rules=rules, **kwargs)


def slot_scenes(plan: SlotPlan, n_drones: int = 30) -> tuple[list[Scene], list[LeaderPath]]:
    """The scene and path of every slot of a plan."""
    loaded = {name: LeaderPath.load(name) for name in set(plan.paths)}
    scenes = []
    if plan.random_fields:
        keys = jax.random.split(jax.random.PRNGKey(plan.seed), len(plan.obstacles))
        for key, m, p in zip(keys, plan.obstacles, plan.paths):
            scenes.append(Scene.random(key, m, n_drones=n_drones, clear_path=loaded[p].trajectory()))
    else:
        cache: dict[int, Scene] = {}
        for m in plan.obstacles:
            if m not in cache:
                cache[m] = Scene.reference(m, n_drones=n_drones)
            scenes.append(cache[m])
    return scenes, [loaded[p] for p in plan.paths]


def build_env_params(cfg) -> EnvParams:
    """The stacked [E, ...] environments of ``cfg``'s training set and seed."""
    from .training_env import check_starts

    plan = plan_slots(cfg.training_set, cfg.num_envs, cfg.seed, cfg.random_fields)
    params = build_slot_params(plan, cfg.n_drones, step_kernel=cfg.step_kernel, rules=cfg.rules)
    check_starts(cfg.task, params)
    return params


def build_seed_params(cfgs: list) -> EnvParams:
    """[S, E, ...] environments of several seeds trained side by side: each
    seed's own, or, where the seeds' slots differ in shape (another obstacle
    count drawn for a small batch), all built together so they share one
    padding and one grid."""
    each = [build_env_params(c) for c in cfgs]
    shapes = {(jax.tree_util.tree_structure(p), tuple(x.shape for x in jax.tree_util.tree_leaves(p))) for p in each}
    if len(shapes) == 1:
        return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *each)
    scenes, paths = [], []
    for c in cfgs:
        sc, pa = slot_scenes(plan_slots(c.training_set, c.num_envs, c.seed, c.random_fields), c.n_drones)
        scenes += sc
        paths += pa
    cfg = cfgs[0]
    joint = build_params(scenes, paths, step_kernel=cfg.step_kernel, rules=cfg.rules)
    return jax.tree_util.tree_map(lambda x: x.reshape((len(cfgs), cfg.num_envs) + x.shape[1:]), joint)
