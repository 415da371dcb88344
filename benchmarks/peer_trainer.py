"""Stable-Baselines3's PPO as a peer of jaxflock's PPO, on the same flock.

The paper trained with Stable-Baselines3. Here both trainers learn movement
vector I on training set ``small`` from the same scenes, with jaxflock's
hyperparameters mapped to SB3's names (:func:`sb3_arguments`), for the same
member drone-steps and five seeds each (jaxflock also with its CPU
kernels, ``--step-kernel --sgd-kernel``, where they build). SB3 steps the flock through
``jaxflock.interop.FlockVectorEnv`` (E swarms x 29 member slots, one jitted
call per step; parameter sharing: one policy for every slot, as the paper's
SuperSuit vector did) behind an SB3 ``VecEnv`` (``jaxflock.interop.sb3.SB3VecEnv``). Every
``--every`` iterations each trainer's policy is kept; afterwards every kept
policy flies the validation suite in jaxflock's evaluator (an SB3 policy as a
jaxflock policy: its network's forward re-written in JAX with its weights,
checked against torch, ``jaxflock.interop.sb3.from_sb3``) and is scored like the shipped
models (survivors less one per unit of leader distance beyond 8).

    python benchmarks/peer_trainer.py --smoke    # seconds: checks that the script works
    python benchmarks/peer_trainer.py --full     # 5 seeds x 3 trainers x 16 M drone-steps (about 45 minutes)
    python benchmarks/peer_trainer.py --full --variant drone_minibatches     # one difference changed

Writes benchmarks/results/peer_trainer.json and peer_trainer.png (validation
score against drone-steps and against wall-clock seconds, mean and range of
the seeds). Needs ``pip install torch==2.13.0 -e ".[sb3]"`` (not in CI).

Differences that remain, by design of each library (docs/training.md):
jaxflock masks the leader's and removed members' rows out of the losses and
the observation statistics; SB3 sees a removed member's slot as a zero
observation with zero reward until its swarm resets (SuperSuit's "black
death"), and its observation statistics include those rows. Both policies are
an unsquashed Gaussian with a learned log std per action, clipped to the box
(jaxflock's default since 2026-12-22, ``MLPNetworks(parametrisation="gaussian")``),
and both normalisers learn every step.

The variants (``--variant``) change one difference at a time from the trainer
as it was before that default (brax's tanh policy, statistics once per
iteration: :func:`before_2026_12_22`), which is what their JSON files measured.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results")


# ---------------------------------------------------------------- the recipe
def jaxflock_config(seed: int, iterations: int, smoke: bool):
    """vector1_small's recipe (experiments/vector1_small.toml) for ``iterations``."""
    from jaxflock.learning.config import PPOConfig

    size = dict(num_envs=8, batch_size=8, num_minibatches=2, unroll_length=10) if smoke else {}
    recipe = dict(approach="vector1", training_set="small", num_envs=64, batch_size=32, num_minibatches=4, seed=seed)
    cfg = PPOConfig(**{**recipe, **size})
    return dataclasses.replace(cfg, num_timesteps=iterations * cfg.drone_steps_per_iteration)


def before_2026_12_22(cfg):
    """``cfg`` with the trainer's defaults as they were when the variants were
    measured: brax's tanh-squashed policy, observation statistics per iteration."""
    from jaxflock.learning.networks import MLPNetworks

    old = MLPNetworks(cfg.policy_hidden_layer_sizes, cfg.value_hidden_layer_sizes, parametrisation="tanh")
    return dataclasses.replace(cfg, network_factory=old, observation_statistics="iteration")


def sb3_arguments(cfg) -> dict:
    """jaxflock's PPO hyperparameters in SB3's names. One SB3 rollout is one
    jaxflock iteration: ``n_steps`` = unrolls x unroll length per slot, over
    ``num_envs * (N - 1)`` slots; ``batch_size`` (SB3: transitions per
    minibatch) = rollout / ``num_minibatches``; ``n_epochs`` =
    ``num_updates_per_batch``. The reward scaling is applied by the
    environment, the observation normalisation by ``VecNormalize``."""
    import torch

    slots = cfg.num_envs * (cfg.n_drones - 1)
    n_steps = cfg.unrolls_per_iteration * cfg.unroll_length
    return dict(
        n_steps=n_steps,
        batch_size=n_steps * slots // cfg.num_minibatches,
        n_epochs=cfg.num_updates_per_batch,
        learning_rate=cfg.learning_rate,
        gamma=cfg.discounting,
        gae_lambda=cfg.gae_lambda,
        clip_range=cfg.clipping_epsilon,
        ent_coef=cfg.entropy_cost,
        vf_coef=cfg.vf_loss_coefficient,
        max_grad_norm=cfg.max_grad_norm,
        normalize_advantage=cfg.normalize_advantage,
        policy_kwargs=dict(
            net_arch=dict(pi=list(cfg.policy_hidden_layer_sizes), vf=list(cfg.value_hidden_layer_sizes)),
            activation_fn=torch.nn.SiLU,
        ),
    )


# ------------------------------------------------- SB3's side of the flock
def sb3_vec_env(cfg):
    """``FlockVectorEnv`` of the run's scenes as an SB3 ``VecEnv``
    (:class:`jaxflock.interop.sb3.SB3VecEnv`), seeded by the run's seed."""
    from jaxflock.interop import sb3

    return sb3.vec_env(
        approach=cfg.approach,
        num_swarms=cfg.num_envs,
        training_set=cfg.training_set,
        episode_length=cfg.episode_length,
        random_starts=cfg.random_starts,
        reward_scaling=cfg.reward_scaling,
        seed=cfg.seed,
    )


# ------------------------------------------------------------------ training
def train_jaxflock(cfg, every: int):
    """jaxflock's PPO; the policy after every ``every`` iterations, with the
    drone-steps and the wall-clock seconds so far (compilation included)."""
    import jax

    from jaxflock.learning.loop import device_mesh, fit, init_state, iteration_of
    from jaxflock.learning.ppo import build_env_params, make_train, policy_from_state

    t0 = time.perf_counter()
    trainer = make_train(cfg)
    mesh = device_mesh()
    params = build_env_params(cfg)
    state = init_state(trainer, jax.random.PRNGKey(cfg.seed), params, mesh)
    kept = []

    def keep(st, metrics, seconds, n):
        it = iteration_of(st)
        kept.append((it * cfg.drone_steps_per_iteration, time.perf_counter() - t0, policy_from_state(cfg, st)))

    fit(trainer, state, params, chunk=every, mesh=mesh, on_chunk=keep)
    return kept


def train_sb3(cfg, every: int, change=None):
    """SB3's PPO on the same flock; kept like :func:`train_jaxflock`.
    ``change``: a function of SB3's keyword arguments (an SB3 variant)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from jaxflock.interop.sb3 import from_sb3, max_abs_difference

    torch.set_num_threads(os.cpu_count() or 1)
    t0 = time.perf_counter()
    env = VecNormalize(sb3_vec_env(cfg), norm_obs=True, norm_reward=False, clip_obs=1e6, gamma=cfg.discounting)
    kwargs = sb3_arguments(cfg) if change is None else change(sb3_arguments(cfg))
    model = PPO("MlpPolicy", env, seed=cfg.seed, device="cpu", verbose=0, **kwargs)
    per_call = every * cfg.drone_steps_per_iteration
    kept = []
    while model.num_timesteps < cfg.num_timesteps:
        model.learn(total_timesteps=per_call, reset_num_timesteps=False)
        kept.append((int(model.num_timesteps), time.perf_counter() - t0, from_sb3(model, env)))
    # the JAX copy against torch on the last rollout's observations: how exactly the kept policies fly SB3's
    error = max_abs_difference(model, kept[-1][2], env.get_original_obs(), env)
    env.close()
    return kept, error


# ------------------------------------------------- jaxflock's variants
def normal_mlp(observation_size, action_size, preprocess_observations_fn):
    """The recipe's 2 x 64 networks with brax's unsquashed Gaussian (as SB3's)
    instead of its tanh-squashed one; the approach's steering clips the action."""
    from brax.training.agents.ppo import networks as ppo_networks

    return ppo_networks.make_ppo_networks(
        observation_size,
        action_size,
        preprocess_observations_fn=preprocess_observations_fn,
        policy_hidden_layer_sizes=(64, 64),
        value_hidden_layer_sizes=(64, 64),
        distribution_type="normal",
    )


def sb3_mlp(observation_size, action_size, preprocess_observations_fn):
    """SB3's networks in brax: an unsquashed Gaussian with one learned log-std
    per action (initially 0), orthogonal initialisation with gain sqrt(2) and
    0.01 on the action-mean layer (the policy starts near zero)."""
    import math

    import jax
    from brax.training.agents.ppo import networks as ppo_networks

    return ppo_networks.make_ppo_networks(
        observation_size,
        action_size,
        preprocess_observations_fn=preprocess_observations_fn,
        policy_hidden_layer_sizes=(64, 64),
        value_hidden_layer_sizes=(64, 64),
        distribution_type="normal",
        noise_std_type="log",
        init_noise_std=1.0,
        policy_network_kernel_init_fn=jax.nn.initializers.orthogonal,
        policy_network_kernel_init_kwargs={"scale": math.sqrt(2.0)},
        value_network_kernel_init_fn=jax.nn.initializers.orthogonal,
        value_network_kernel_init_kwargs={"scale": math.sqrt(2.0)},
        mean_kernel_init_fn=jax.nn.initializers.orthogonal,
        mean_kernel_init_kwargs={"scale": 0.01},
    )


#: One difference from SB3 changed at a time (``--variant``), each with the CPU
#: kernels where the variant allows (the SGD kernel computes tanh-Gaussian
#: recipes' networks only).
VARIANTS = {
    "drone_minibatches": lambda cfg: dataclasses.replace(
        cfg, step_kernel=True, sgd_kernel=True, minibatch_unit="drone"
    ),
    "normal_distribution": lambda cfg: dataclasses.replace(cfg, step_kernel=True, network_factory=normal_mlp),
    "sb3_networks": lambda cfg: dataclasses.replace(cfg, step_kernel=True, network_factory=sb3_mlp),
    "rollout_advantages": lambda cfg: dataclasses.replace(cfg, step_kernel=True, sgd_kernel=True, advantages="rollout"),
    # SB3's value loss: vf_coef * mse, i.e. brax's 0.5 * mse with twice the coefficient
    "sb3_value_loss_scale": lambda cfg: dataclasses.replace(
        cfg, step_kernel=True, sgd_kernel=True, vf_loss_coefficient=2 * cfg.vf_loss_coefficient
    ),
    # SB3's data: a removed member's zero rows stay in the losses, the advantage normalisation
    # and the observation statistics until its swarm resets ("black death" on FlockVectorEnv)
    "dead_rows_kept": lambda cfg: dataclasses.replace(cfg, step_kernel=True, sgd_kernel=True, dead_rows="kept"),
    # SB3's parts together: its policy, GAE once per rollout, minibatches of single drones
    "sb3_parts_together": lambda cfg: dataclasses.replace(
        cfg, step_kernel=True, network_factory=sb3_mlp, advantages="rollout", minibatch_unit="drone"
    ),
    # SB3's episode end at the path's end: a time limit, bootstrapped (FlockVectorEnv's way)
    "path_end_truncation": lambda cfg: dataclasses.replace(
        cfg, step_kernel=True, sgd_kernel=True, path_end="truncation"
    ),
    # SB3's observation normalisation: VecNormalize's statistics, updated every step before acting
    "step_statistics": lambda cfg: dataclasses.replace(
        cfg, step_kernel=True, sgd_kernel=True, observation_statistics="step"
    ),
    # every difference this trainer can switch at once: SB3's policy, GAE once per rollout,
    # single-drone minibatches, removed members' rows kept, SB3's value-loss scale and its
    # 40-step rollouts (one unroll of 40 steps per iteration: the same transitions)
    "sb3_all": lambda cfg: dataclasses.replace(
        cfg,
        step_kernel=True,
        network_factory=sb3_mlp,
        advantages="rollout",
        minibatch_unit="drone",
        dead_rows="kept",
        vf_loss_coefficient=2 * cfg.vf_loss_coefficient,
        unroll_length=2 * cfg.unroll_length,
        batch_size=cfg.batch_size // 2,
    ),
}
# the default with the kernels again (peer_trainer.json's jaxflock_kernels runs), for its training returns
VARIANTS["kernels_again"] = lambda cfg: dataclasses.replace(cfg, step_kernel=True, sgd_kernel=True)
# SB3's parts with its per-step observation statistics, but SPEC 5's end of the path
VARIANTS["sb3_all_step_statistics"] = lambda cfg: dataclasses.replace(
    VARIANTS["sb3_all"](cfg), observation_statistics="step"
)
# jaxflock's own trainer (with its kernels) with SB3's two data differences only: the
# per-step observation statistics and the end of the path as a bootstrapped time limit
VARIANTS["sb3_data"] = lambda cfg: dataclasses.replace(
    cfg, step_kernel=True, sgd_kernel=True, observation_statistics="step", path_end="truncation"
)
# SB3's policy parametrisation with its per-step observation statistics, nothing else
VARIANTS["sb3_networks_step_statistics"] = lambda cfg: dataclasses.replace(
    VARIANTS["sb3_networks"](cfg), observation_statistics="step"
)
# and with SB3's episode end at the path's end and its per-step observation statistics too
VARIANTS["sb3_all_data"] = lambda cfg: dataclasses.replace(
    VARIANTS["sb3_all"](cfg), path_end="truncation", observation_statistics="step"
)
# every variant is a change from the trainer as it was measured against (before_2026_12_22);
# a variant's own network_factory or statistics replace the old ones
VARIANTS = {name: (lambda cfg, _v=v: _v(before_2026_12_22(cfg))) for name, v in VARIANTS.items()}


def _initial_std(std: float):
    def change(cfg):
        from jaxflock.learning.networks import MLPNetworks

        net = MLPNetworks(cfg.policy_hidden_layer_sizes, cfg.value_hidden_layer_sizes, initial_std=std)
        return dataclasses.replace(cfg, network_factory=net)

    return change


#: Changes from today's default (since 2026-12-22, under the amended rules), paired
#: with the SB3 runs of peer_trainer.json, the comparison of that default.
DEFAULT_VARIANTS = {
    # the Gaussian's exploration noise starting at half SB3's standard deviation
    "default_initial_std_0.5": _initial_std(0.5),
    "default_initial_std_0.25": _initial_std(0.25),
    "default_initial_std_2": _initial_std(2.0),
    # SGD minibatches of single drones' trajectories from every swarm, not whole swarms
    "default_drone_minibatches": lambda cfg: dataclasses.replace(cfg, minibatch_unit="drone"),
    # GAE once per rollout with the rollout's values (SB3's), not per minibatch with the current ones
    "default_rollout_advantages": lambda cfg: dataclasses.replace(cfg, advantages="rollout"),
    # SB3's value loss for the same vf_coef: vf_coef * mse, i.e. brax's 0.5 * mse with twice the coefficient
    "default_value_loss_scale": lambda cfg: dataclasses.replace(cfg, vf_loss_coefficient=2 * cfg.vf_loss_coefficient),
}


def _adam_eps(kwargs: dict) -> dict:
    policy = dict(kwargs["policy_kwargs"], optimizer_kwargs={"eps": 1e-8})  # optax's default
    return dict(kwargs, policy_kwargs=policy)


def _value_loss_as_ours(kwargs: dict) -> dict:
    # jaxflock's value loss is vf_coef * 0.5 * mean squared error (brax's), SB3's vf_coef * mse
    return dict(kwargs, vf_coef=kwargs["vf_coef"] * 0.5)


#: SB3 moved toward jaxflock, one difference at a time (``--variant sb3_...``).
SB3_VARIANTS = {
    "sb3_adam_eps": _adam_eps,
    "sb3_value_loss": _value_loss_as_ours,
    # SB3 as it is, again: its training returns, and whether its runs repeat
    "sb3_again": lambda kwargs: kwargs,
}


def run_variant(name: str, seeds, iterations: int, every: int, scenes: int, out: str) -> int:
    """Train one variant (of jaxflock, or of SB3) and pair it with the SB3 runs of peer_trainer.json."""
    import json

    from jaxflock.outputs import write_json
    from jaxflock.runtime import machine_info

    # the comparison the variants pair with: the newest run, else the one kept from 2026-12-20
    path = os.path.join(RESULTS, "peer_trainer.json")
    if not os.path.exists(path):
        path = os.path.join(RESULTS, "peer_trainer_2026-12-20.json")
    with open(path) as fh:
        base = json.load(fh)
    if base["iterations"] != iterations or base["kept_every_iterations"] != every:
        raise SystemExit("peer_trainer: --variant needs the --iterations/--every of peer_trainer.json")
    runs = []
    for seed in seeds:
        if name in SB3_VARIANTS:
            kept, _ = train_sb3(jaxflock_config(seed, iterations, False), every, SB3_VARIANTS[name])
        else:
            kept = train_jaxflock(_variant(name)(jaxflock_config(seed, iterations, False)), every)
        print(f"seed {seed}: {name} done in {kept[-1][1]:.0f} s", file=sys.stderr, flush=True)
        vals = validate([p for _, _, p in kept], scenes, None)
        rets = training_returns([p for _, _, p in kept], jaxflock_config(seed, iterations, False))
        runs.append([{"drone_steps": d, "seconds": s, **v, **r} for (d, s, _), v, r in zip(kept, vals, rets)])
    curve = summarise_curve(runs)
    result = {
        "benchmark": "peer_trainer",
        "variant": name,
        "machine": machine_info(),
        "seeds": len(seeds),
        "config": (
            {
                k: (str(v) if k == "policy_kwargs" else v)
                for k, v in SB3_VARIANTS[name](sb3_arguments(jaxflock_config(0, iterations, False))).items()
            }
            if name in SB3_VARIANTS
            else _variant(name)(jaxflock_config(0, iterations, False)).to_json()
        ),
        # what its SB3 pairs are: today's default's comparison, or the SB3 rerun made beside
        # the variants of the trainer before 2026-12-22
        "base": "default" if name in DEFAULT_VARIANTS else "before_2026_12_22",
        "curve": curve,
        "raw": runs,
    }
    result = pair_with_same_cpu(result, RESULTS)
    write_json(out, result)
    each = result["paired_variant_minus_sb3_at_each_point"]
    pair = (
        "no SB3 runs on this CPU to pair with"
        if each is None
        else (f"paired - sb3 {each[-1]['mean']:+.2f} [{each[-1]['ci_low']:+.2f}, {each[-1]['ci_high']:+.2f}]")
    )
    print(
        f"{name}: final score {curve[-1]['score_mean']:.2f} (alive {curve[-1]['alive_mean']:.1f}, distance "
        f"{curve[-1]['distance_mean']:.1f}); {pair}; wrote {out}"
    )
    return 0


def _variant(name: str):
    return DEFAULT_VARIANTS[name] if name in DEFAULT_VARIANTS else VARIANTS[name]


def pair_with_same_cpu(result: dict, results_dir: str) -> dict:
    """``result`` (a variant's) with its paired difference from SB3 at every kept point,
    over seeds and scenes, against the SB3 runs recorded on its own CPU
    (``paired_with`` names them; None and None where there are none)."""
    from jaxflock.results.statistics import paired

    ref = _same_machine_sb3(result, results_dir)
    if ref is None or result.get("variant") == "sb3_again":
        return dict(result, paired_with=None, paired_variant_minus_sb3_at_each_point=None)
    sb3 = ref[1][: len(result["raw"])]  # the same seeds, 0 .. n-1, pair by pair
    each = [
        {
            "drone_steps": a[0]["drone_steps"],
            **paired([x for r in a for x in r["scores"]], [x for r in b for x in r["scores"]]),
        }
        for a, b in zip(zip(*result["raw"]), zip(*sb3))
    ]
    return dict(result, paired_with=ref[0], paired_variant_minus_sb3_at_each_point=each)


# ---------------------------------------------------------------- evaluation
def score_rows(per_scene) -> list[float]:
    from jaxflock.results.experiment import selection_score

    return [selection_score(r["alive_end"], r["mean_leader_distance"]) for r in per_scene]


def validate(policies, scenes: int, steps: int | None) -> list[dict]:
    import jaxflock

    suite = jaxflock.Suite.named("validation", scenes=scenes)
    ev = jaxflock.evaluate([(f"p{k}", p) for k, p in enumerate(policies)], suite, steps=steps)
    out = []
    for r in ev.results:
        rows = r.per_scene
        out.append(
            {
                "scores": score_rows(rows),
                "alive": [x["alive_end"] for x in rows],
                "distance": [x["mean_leader_distance"] for x in rows],
            }
        )
    return out


TRAINING_RETURN_KEYS = ("reward_per_member_step", "training_leader_distance", "removals_per_1000_member_steps")


def training_returns(policies, cfg, steps: int = 1000, seed: int = 12345) -> list[dict]:
    """What both trainers maximise, measured where they learn it: each policy
    (deterministic) flies ``cfg``'s training environment (its scenes, random
    starts, SPEC 5's episode ends, auto-reset) in ``cfg.num_envs`` swarms for
    ``steps`` steps from one fixed key, so every policy meets the same starts.
    Per policy: SPEC 5's reward per member-step (unscaled), the removals per
    1000 member-steps and the mean leader distance of the members flying."""
    import functools

    from jaxflock.learning import training_env
    from jaxflock.learning.ppo import build_env_params

    rl = cfg.task
    params = build_env_params(cfg)
    reset = jax.vmap(functools.partial(training_env.reset, cfg=rl))
    step = jax.vmap(functools.partial(training_env.step, cfg=rl))

    @jax.jit
    def fly(policy, key):
        def body(state, _):
            new = step(params, state, policy.act(state.obs, None))
            dist = jnp.linalg.norm(state.swarm.pos - state.swarm.pos[:, :1], axis=-1)
            removed = new.member_done & ~(new.done & ~new.truncated)[:, None]  # not the episode's own end
            sums = (jnp.sum(new.reward), jnp.sum(new.valid), jnp.sum(removed), jnp.sum(jnp.where(new.valid, dist, 0.0)))
            return new, sums

        _, sums = jax.lax.scan(body, reset(params, jax.random.split(key, cfg.num_envs)), None, length=steps)
        return tuple(jnp.sum(x) for x in sums)

    out = []
    for policy in policies:
        reward, valid, removed, dist = (float(x) for x in fly(policy, jax.random.PRNGKey(seed)))
        out.append(
            {
                "reward_per_member_step": reward / valid,  # the task's rewards are unscaled
                "removals_per_1000_member_steps": 1000.0 * removed / valid,
                "training_leader_distance": dist / valid,
            }
        )
    return out


def summarise_curve(runs: list[list[dict]]) -> list[dict]:
    """Per kept point: drone-steps, seconds (mean of seeds) and the seeds' scores."""
    points = []
    for k in range(min(len(r) for r in runs)):
        scores = [float(np.mean(r[k]["scores"])) for r in runs]
        points.append(
            {
                "drone_steps": runs[0][k]["drone_steps"],
                "seconds": float(np.mean([r[k]["seconds"] for r in runs])),
                "score_mean": float(np.mean(scores)),
                "score_min": float(min(scores)),
                "score_max": float(max(scores)),
                "scores": scores,
                "alive_mean": float(np.mean([np.mean(r[k]["alive"]) for r in runs])),
                "distance_mean": float(np.mean([np.mean(r[k]["distance"]) for r in runs])),
                **{
                    f"{key}_mean": float(np.mean([r[k][key] for r in runs]))
                    for key in TRAINING_RETURN_KEYS
                    if key in runs[0][k]
                },
            }
        )
    return points


def plot(result, out_png):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, colour in (("jaxflock", "tab:blue"), ("jaxflock_kernels", "tab:green"), ("sb3", "tab:orange")):
        if name not in result["curves"]:
            continue
        pts = result["curves"][name]
        for ax, key in zip(axes, ("drone_steps", "seconds")):
            x = [p[key] for p in pts]
            ax.plot(
                x,
                [p["score_mean"] for p in pts],
                "-o",
                color=colour,
                ms=3,
                label=f"{result['labels'][name]} (mean of {result['seeds']} seeds)",
            )
            ax.fill_between(x, [p["score_min"] for p in pts], [p["score_max"] for p in pts], color=colour, alpha=0.2)
    axes[0].set_xlabel("member drone-steps trained")
    axes[1].set_xlabel("wall-clock seconds (training, compilation included)")
    axes[1].set_xscale("log")
    for ax in axes:
        ax.set_ylabel("validation score (survivors - max(0, distance - 8))")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(
        f"movement vector I, set small: jaxflock PPO vs Stable-Baselines3 PPO "
        f"(validation suite, {result['validation_scenes']} scenes; band: range of seeds)",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def _same_machine_sb3(data: dict, results_dir: str) -> tuple[str, list] | None:
    """The SB3 runs recorded on the CPU ``data`` was: the SB3 rerun
    (``peer_trainer_sb3_again.json``) or a whole comparison's (``peer_trainer.json``,
    or an earlier one kept as ``peer_trainer_<when>.json``). XLA compiles for the host,
    so runs on another CPU are other draws of the chaotic flock; they are not paired."""
    import glob
    import json

    # a variant of the trainer before 2026-12-22: the SB3 rerun made beside those variants
    # first; a variant of today's default: that default's comparison only
    if data.get("base") == "default":
        paths = [os.path.join(results_dir, "peer_trainer.json")]
    else:
        paths = [
            os.path.join(results_dir, "peer_trainer_sb3_again.json"),
            os.path.join(results_dir, "peer_trainer.json"),
        ]
        paths += sorted(glob.glob(os.path.join(results_dir, "peer_trainer_*.json")))
    for path in dict.fromkeys(paths):  # each file once, in that order
        if not os.path.exists(path):
            continue
        with open(path) as fh:
            ref = json.load(fh)
        if ref["machine"]["cpu"] != data["machine"]["cpu"]:
            continue
        if "variant" not in ref:
            return os.path.basename(path), ref["raw"]["sb3"]
        if ref["variant"] == "sb3_again":
            return os.path.basename(path), ref["raw"]
    return None


def variant_table(results_dir: str = RESULTS, base: str = "before_2026_12_22") -> str:
    """The markdown table of every ``peer_trainer_<variant>.json`` changed from
    ``base`` (``before_2026_12_22``, or ``default``: today's): the CPU it ran
    on, the final kept point's validation score, survivors and distance, the paired
    difference from the SB3 runs of the same CPU, and, where recorded, the training
    returns (:func:`training_returns`)."""
    import glob
    import json

    rows = [
        "| variant | CPU | validation score at 16 M | alive | distance | paired - SB3 (same CPU) "
        "| reward per member-step (training env) | its leader distance | removals per 1000 member-steps |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    found = []
    whole = os.path.join(results_dir, "peer_trainer.json")
    if base == "default" and os.path.exists(whole):
        # the default itself on the variants' seeds (0 .. 2), from the comparison they pair with
        with open(whole) as fh:
            ref = json.load(fh)
        runs = ref["raw"]["jaxflock"][:3]
        found.append(
            dict(variant="default", base="default", machine=ref["machine"], raw=runs, curve=summarise_curve(runs))
        )
    for path in sorted(glob.glob(os.path.join(results_dir, "peer_trainer_*.json"))):
        with open(path) as fh:
            found.append(json.load(fh))
    for data in found:
        if "variant" not in data:  # an earlier whole comparison, kept beside this one
            continue
        if data.get("base", "before_2026_12_22") != base:
            continue
        last = data["curve"][-1]
        each = pair_with_same_cpu(data, results_dir)["paired_variant_minus_sb3_at_each_point"]
        if each is None:
            pair = "-"
        else:
            p = each[-1]
            pair = f"{p['mean']:+.2f} [{p['ci_low']:+.2f}, {p['ci_high']:+.2f}]"
        returns = [last.get(f"{k}_mean") for k in TRAINING_RETURN_KEYS]
        rows.append(
            f"| `{data['variant']}` | {data['machine']['cpu'].split(' ')[0].replace('(R)', '')} | {last['score_mean']:.2f} | "
            f"{last['alive_mean']:.1f} | {last['distance_mean']:.1f} | {pair} | "
            + " | ".join("-" if v is None else f"{v:.{d}f}" for v, d in zip(returns, (2, 2, 3)))
            + " |"
        )
    return "\n".join(rows)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument("--smoke", action="store_true", help="tiny sizes, one seed: checks that the script works")
    mode.add_argument("--full", action="store_true", help="--seeds seeds per trainer, --iterations each")
    mode.add_argument("--table", action="store_true", help="print the variants' table (docs/peer_trainer.md) and stop")
    parser.add_argument("--seeds", type=int, default=5, help="with --full: seeds 0 .. N-1 per trainer (5)")
    parser.add_argument("--iterations", type=int, default=216, help="with --full: 74,240 drone-steps each (216)")
    parser.add_argument("--every", type=int, default=27, help="with --full: keep a policy every this many (27)")
    parser.add_argument(
        "--variant",
        choices=sorted(VARIANTS) + sorted(SB3_VARIANTS) + sorted(DEFAULT_VARIANTS),
        default=None,
        help="with --full: train only this jaxflock variant, paired with peer_trainer.json's SB3 runs",
    )
    parser.add_argument("--out", default=None, help="default benchmarks/results/peer_trainer[_VARIANT].json")
    args = parser.parse_args(argv)
    if args.table:
        print("Changes from the trainer before 2026-12-22:\n\n" + variant_table())
        print("\nChanges from today's default (since 2026-12-22):\n\n" + variant_table(base="default"))
        return 0
    if args.out is None:
        args.out = os.path.join(RESULTS, "peer_trainer" + (f"_{args.variant}" if args.variant else "") + ".json")
    from jaxflock.outputs import write_json
    from jaxflock.results.statistics import paired
    from jaxflock.runtime import enable_compilation_cache, machine_info, quiet_cache_warnings

    quiet_cache_warnings()
    enable_compilation_cache()
    if args.variant is not None:
        if args.smoke:
            raise SystemExit("peer_trainer: --variant runs with --full")
        return run_variant(args.variant, (0, 1, 2), args.iterations, args.every, 16, args.out)
    from jaxflock.native import mlp_kernel, step_kernel

    seeds, iterations, every = ((0,), 2, 1) if args.smoke else (tuple(range(args.seeds)), args.iterations, args.every)
    scenes, steps = (2, 200) if args.smoke else (16, None)
    trainers = ("jaxflock", "sb3")
    if step_kernel.available() and mlp_kernel.available():  # jaxflock with its CPU kernels, a third line
        trainers = ("jaxflock", "jaxflock_kernels", "sb3")
    raw = {name: [] for name in trainers}
    torch_error = []
    for seed in seeds:
        cfg = jaxflock_config(seed, iterations, args.smoke)
        for name in trainers:
            print(f"seed {seed}: training {name} for {cfg.num_timesteps:,} drone-steps", file=sys.stderr, flush=True)
            if name == "jaxflock":
                kept = train_jaxflock(cfg, every)
            elif name == "jaxflock_kernels":
                kept = train_jaxflock(dataclasses.replace(cfg, step_kernel=True, sgd_kernel=True), every)
            else:
                kept, err = train_sb3(cfg, every)
                torch_error.append(err)
            print(
                f"seed {seed}: {name} done in {kept[-1][1]:.0f} s; validating {len(kept)} policies",
                file=sys.stderr,
                flush=True,
            )
            vals = validate([p for _, _, p in kept], scenes, steps)
            rets = training_returns([p for _, _, p in kept], cfg, steps=steps or 1000)
            raw[name].append([{"drone_steps": d, "seconds": s, **v, **r} for (d, s, _), v, r in zip(kept, vals, rets)])
    curves = {name: summarise_curve(runs) for name, runs in raw.items()}
    # paired at equal drone-steps (the last kept point): per seed and scene
    last = {name: [r[-1] for r in runs] for name, runs in raw.items()}
    diffs_j = [s for r in last["jaxflock"] for s in r["scores"]]
    diffs_s = [s for r in last["sb3"] for s in r["scores"]]
    diffs_k = [s for r in last.get("jaxflock_kernels", []) for s in r["scores"]]
    sb3_final = curves["sb3"][-1]["score_mean"]
    reach = next((p for p in curves["jaxflock"] if p["score_mean"] >= sb3_final), None)
    reach_k = next((p for p in curves.get("jaxflock_kernels", []) if p["score_mean"] >= sb3_final), None)
    # paired jaxflock - sb3 at every kept point (equal drone-steps), over seeds and scenes
    each = [
        {
            "drone_steps": a[0]["drone_steps"],
            **paired([x for r in a for x in r["scores"]], [x for r in b for x in r["scores"]]),
        }
        for a, b in zip(zip(*raw["jaxflock"]), zip(*raw["sb3"]))
    ]
    each_k = [
        {
            "drone_steps": a[0]["drone_steps"],
            **paired([x for r in a for x in r["scores"]], [x for r in b for x in r["scores"]]),
        }
        for a, b in zip(zip(*raw.get("jaxflock_kernels", [])), zip(*raw["sb3"]))
    ]
    cfg = jaxflock_config(0, iterations, args.smoke)
    result = {
        "benchmark": "peer_trainer",
        "mode": "smoke" if args.smoke else "full",
        "machine": machine_info(),
        "approach": "vector1",
        "training_set": "small",
        "seeds": len(seeds),
        "drone_steps": cfg.num_timesteps,
        "iterations": iterations,
        "kept_every_iterations": every,
        "validation_scenes": scenes,
        "validation_steps": steps,
        "jaxflock_config": cfg.to_json(),
        "sb3_arguments": {k: (str(v) if k == "policy_kwargs" else v) for k, v in sb3_arguments(cfg).items()},
        "labels": {
            "jaxflock": "jaxflock PPO",
            "jaxflock_kernels": "jaxflock PPO, CPU kernels",
            "sb3": "Stable-Baselines3 PPO",
        },
        "drone_steps_per_second": {
            name: float(np.mean([r[-1]["drone_steps"] / r[-1]["seconds"] for r in runs])) for name, runs in raw.items()
        },
        "sb3_policy_in_jax_max_abs_error": max(torch_error) if torch_error else None,
        "curves": curves,
        "final_paired_jaxflock_minus_sb3": paired(diffs_j, diffs_s),
        "paired_jaxflock_minus_sb3_at_each_point": each,
        "final_paired_jaxflock_kernels_minus_sb3": paired(diffs_k, diffs_s) if diffs_k else None,
        "paired_jaxflock_kernels_minus_sb3_at_each_point": each_k or None,
        "sb3_final_score": sb3_final,
        "jaxflock_seconds_to_sb3_final_score": None if reach is None else reach["seconds"],
        "sb3_seconds": curves["sb3"][-1]["seconds"],
        "wall_clock_ratio_sb3_over_jaxflock_to_that_score": (
            None if reach is None else curves["sb3"][-1]["seconds"] / reach["seconds"]
        ),
        "jaxflock_kernels_seconds_to_sb3_final_score": None if reach_k is None else reach_k["seconds"],
        "wall_clock_ratio_sb3_over_jaxflock_kernels_to_that_score": (
            None if reach_k is None else curves["sb3"][-1]["seconds"] / reach_k["seconds"]
        ),
        "raw": raw,
    }
    write_json(args.out, result)
    plot(result, os.path.splitext(args.out)[0] + ".png")
    p = result["final_paired_jaxflock_minus_sb3"]
    print(
        f"final validation score: jaxflock {curves['jaxflock'][-1]['score_mean']:.2f}, sb3 {sb3_final:.2f}; "
        f"paired jaxflock - sb3 {p['mean']:+.2f} [{p['ci_low'] if p['ci_low'] is None else round(p['ci_low'], 2)}, "
        f"{p['ci_high'] if p['ci_high'] is None else round(p['ci_high'], 2)}]"
    )
    pk = result["final_paired_jaxflock_kernels_minus_sb3"]
    if pk is not None:
        print(
            f"with the CPU kernels: {curves['jaxflock_kernels'][-1]['score_mean']:.2f}; paired - sb3 {pk['mean']:+.2f} "
            f"[{pk['ci_low'] if pk['ci_low'] is None else round(pk['ci_low'], 2)}, "
            f"{pk['ci_high'] if pk['ci_high'] is None else round(pk['ci_high'], 2)}]; SB3's final score in "
            + ("never" if reach_k is None else f"{reach_k['seconds']:.0f} s")
        )
    ratio = result["wall_clock_ratio_sb3_over_jaxflock_to_that_score"]
    reached = "never" if reach is None else f"{reach['seconds']:.0f} s"
    print(
        f"jaxflock reached SB3's final score in {reached} vs SB3's {result['sb3_seconds']:.0f} s"
        + ("" if ratio is None else f" ({ratio:.1f}x)")
    )
    print(f"wrote {args.out} and {os.path.splitext(args.out)[0]}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
