"""The configuration of a training run: a frozen, validated value.

:class:`PPOConfig` holds every setting a run's result depends on. The
approach, the reward, the truncation and the network factory are values
(a user builds them in a notebook and puts them here); the command line and
the TOML recipes give registered names instead, which are resolved here. What
is saved (``config.json``, checkpoints, model files) are the names and the
observation and action sizes, so a saved run says what it was trained with.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

from .. import checks
from ..sim.rules import Rules
from ..sim.scene import MAX_TRAINING_SEED
from ..task import approaches
from . import rewards, training_env
from .networks import MLP_RECORD, MLPNetworks, factory_name, recorded_mlp
from .training_sets import TRAINING_SETS

#: Fields written to config.json only when not at their default, so every
#: configuration saved before they existed stays equal to itself.
_WRITTEN_WHEN_SET = {
    "sgd_kernel": False,
    "step_kernel": False,
    "reward": "spec5",
    "truncation": "spec5",
    "minibatch_unit": "swarm",
    "advantages": "minibatch",
    "dead_rows": "masked",
    "path_end": "termination",
    "observation_statistics": "iteration",
}
MINIBATCH_UNITS = ("swarm", "drone")
ADVANTAGES = ("minibatch", "rollout")
DEAD_ROWS = ("masked", "kept")
OBSERVATION_STATISTICS = ("iteration", "step")


#: The largest loss coefficient or scale: the losses are float32 sums, and a
#: factor beyond this turns an ordinary loss into infinity (then NaN).
MAX_COEFFICIENT = 1e6


def _rules(name, value):
    if isinstance(value, Rules):
        return value
    if not isinstance(value, str):
        raise ValueError(f"{name} must be a rule set (default, paper, or field=value pairs), got {value!r}")
    return Rules.parse(value)


def _coefficient(name, value):
    return checks.number(name, value, 0.0, MAX_COEFFICIENT)


def _scale(name, value):
    return checks.number(name, value, above=0.0, maximum=MAX_COEFFICIENT)


def _ratio(name, value):
    return checks.number(name, value, above=0.0, below=1.0)


def _discount(name, value):
    return checks.number(name, value, above=0.0, maximum=1.0)


def _learning_rate(name, value):
    return checks.number(name, value, above=0.0, maximum=1.0)


def _count(name, value):
    return checks.integer(name, value, 1)


def _timesteps(name, value):
    return checks.integer(name, value, 1, 10**15)


def _drones(name, value):
    return checks.integer(name, value, 2)


def _training_set(name, value):
    if value not in TRAINING_SETS:
        raise checks.SettingError(f"unknown training set {value!r}: use one of {', '.join(TRAINING_SETS)}")
    return value


def _training_seed(name, value):
    # suites draw their scenes from PRNGKey(10000 + k) and up: training keys stay clear of them
    try:
        return checks.integer(name, value, 0, MAX_TRAINING_SEED)
    except checks.SettingError as err:
        raise checks.SettingError(f"{err} (larger keys belong to the evaluation suites)") from None


#: The check of every plain field of :class:`PPOConfig`, by field name: the one
#: rule the API, the TOML recipes and ``jaxflock train``'s flags share.
FIELD_CHECKS: dict[str, Callable] = {
    "num_timesteps": _timesteps,
    "num_envs": _count,
    "unroll_length": _count,
    "batch_size": _count,
    "num_minibatches": _count,
    "num_updates_per_batch": _count,
    "episode_length": _count,
    "learning_rate": _learning_rate,
    "entropy_cost": _coefficient,
    "discounting": _discount,
    "gae_lambda": checks.fraction,
    "clipping_epsilon": _ratio,
    "vf_loss_coefficient": _coefficient,
    "max_grad_norm": checks.optional(_scale),
    "reward_scaling": _scale,
    "policy_hidden_layer_sizes": checks.sizes,
    "value_hidden_layer_sizes": checks.sizes,
    "n_drones": _drones,
    "seed": _training_seed,
    "minibatch_unit": lambda n, v: checks.choice(n, v, MINIBATCH_UNITS),
    "advantages": lambda n, v: checks.choice(n, v, ADVANTAGES),
    "dead_rows": lambda n, v: checks.choice(n, v, DEAD_ROWS),
    "path_end": lambda n, v: checks.choice(n, v, training_env.PATH_ENDS),
    "observation_statistics": lambda n, v: checks.choice(n, v, OBSERVATION_STATISTICS),
    "training_set": _training_set,
    "rules": _rules,
    **{
        name: checks.boolean
        for name in (
            "sgd_kernel",
            "step_kernel",
            "normalize_observations",
            "normalize_advantage",
            "random_starts",
            "random_fields",
        )
    },
}


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Everything a training run depends on (frozen; saved with checkpoints).

    PPO hyperparameters are named as in ``brax.training.agents.ppo.train``.

    Attributes (beyond brax's):
      approach: the :class:`~jaxflock.task.approaches.Approach` to learn (a value,
        or a registered name, stored as its value).
      reward, truncation: functions of :mod:`jaxflock.learning.rewards` (values
        or registered names; SPEC 5's by default).
      network_factory: brax's ``network_factory(obs_size, action_size, ...)``;
        None: :class:`~jaxflock.learning.networks.MLPNetworks` of the two
        hidden-size fields.
      minibatch_unit, advantages, dead_rows, path_end, observation_statistics:
        where the trainer may do as other PPOs do; each default is brax's way
        and the shipped recipes'. ``minibatch_unit``: ``"swarm"`` (whole
        swarm-trajectories) or ``"drone"`` (single drones' trajectories from
        all swarms). ``advantages``: ``"minibatch"`` (GAE in each
        minibatch's loss) or ``"rollout"`` (once per iteration, before SGD).
        ``dead_rows``: a removed member's rows ``"masked"`` or ``"kept"``
        (zero rows counted until the episode ends). ``path_end``: the path's
        end is a ``"termination"`` (SPEC 5) or a bootstrapped
        ``"truncation"``. ``observation_statistics``: the normaliser learns
        once per ``"iteration"`` or every ``"step"`` before acting. What
        each does and what it measured: docs/training.md and
        docs/peer_trainer.md.
      rules: the rule set of the learning environment (a
        :class:`~jaxflock.sim.rules.Rules` or its name: ``default``, ``paper``).
      step_kernel, sgd_kernel: the CPU kernels (:mod:`jaxflock.native.kernels`): the
        same functions to float32 rounding, so another draw of the same recipe.
    """

    approach: approaches.Approach | str = "vector2"
    training_set: str = "small"
    num_timesteps: int = 2_000_000
    num_envs: int = 32
    unroll_length: int = 20
    batch_size: int = 32
    num_minibatches: int = 4
    num_updates_per_batch: int = 2
    learning_rate: float = 1e-3
    entropy_cost: float = 1e-3
    discounting: float = 0.97
    gae_lambda: float = 0.95
    clipping_epsilon: float = 0.2
    vf_loss_coefficient: float = 0.5
    max_grad_norm: float | None = 1.0
    normalize_observations: bool = True
    normalize_advantage: bool = True
    reward_scaling: float = 0.01
    episode_length: int = 1000
    policy_hidden_layer_sizes: tuple[int, ...] = (64, 64)
    value_hidden_layer_sizes: tuple[int, ...] = (64, 64)
    random_starts: bool = True
    random_fields: bool = False
    n_drones: int = 30
    seed: int = 0
    sgd_kernel: bool = False
    step_kernel: bool = False
    reward: Callable | str = "spec5"
    truncation: Callable | str = "spec5"
    network_factory: Callable | None = None
    minibatch_unit: str = "swarm"
    advantages: str = "minibatch"
    rules: Rules | str = "default"
    dead_rows: str = "masked"
    path_end: str = "termination"
    observation_statistics: str = "iteration"

    def __post_init__(self):
        spec = approaches.get(self.approach)
        object.__setattr__(self, "approach", spec)
        if spec == approaches.BOIDS:
            raise ValueError("boids has fixed weights and nothing to learn: pick another approach")
        if not (math.isfinite(spec.action_low) and math.isfinite(spec.action_high)):
            raise ValueError(
                f"approach {spec.name!r} has an unbounded action box [{spec.action_low:g}, {spec.action_high:g}]: "
                "a policy's squashed output cannot cover it; pick another approach"
            )
        object.__setattr__(self, "reward", rewards.resolve(self.reward, "reward"))
        object.__setattr__(self, "truncation", rewards.resolve(self.truncation, "truncation"))
        if self.network_factory is not None and not callable(self.network_factory):
            raise ValueError(f"network_factory must be a function, got {self.network_factory!r}")
        for name, check in FIELD_CHECKS.items():
            object.__setattr__(self, name, check(name, getattr(self, name)))
        if isinstance(self.network_factory, MLPNetworks):
            self._take_mlp_sizes(self.network_factory)
        if self.path_end != "termination" and not spec.per_drone:
            raise ValueError(
                f"path_end={self.path_end!r} is for the per-drone trainer: approach {spec.name!r} trains through "
                "brax's own PPO, which ends every episode at the path's end by termination"
            )
        if (self.batch_size * self.num_minibatches) % self.num_envs:
            raise ValueError(
                f"batch_size * num_minibatches ({self.batch_size} * {self.num_minibatches} = "
                f"{self.batch_size * self.num_minibatches}) must be divisible by num_envs "
                f"({self.num_envs})"
            )

    def _take_mlp_sizes(self, net: MLPNetworks) -> None:
        """An :class:`MLPNetworks` factory's sizes become the two hidden-size
        fields, so the record states the networks that ran and a run reloads
        without the factory; a SiLU one is the default and is kept as None."""
        default = dataclasses.fields(self)
        defaults = {f.name: f.default for f in default}
        for field, sizes in (
            ("policy_hidden_layer_sizes", net.policy_hidden),
            ("value_hidden_layer_sizes", net.value_hidden),
        ):
            given = getattr(self, field)
            if given != defaults[field] and given != sizes:
                raise ValueError(
                    f"network_factory={net!r} has {field.split('_')[0]} hidden sizes {sizes}, "
                    f"but {field}={given}: give one of them"
                )
            object.__setattr__(self, field, sizes)
        if net.activation == "silu":
            object.__setattr__(self, "network_factory", None)

    @property
    def trainer(self) -> str:
        """ "jaxflock" (per-drone, :func:`~jaxflock.learning.ppo.make_train`) or
        "brax" (one action per swarm, through brax's own ``ppo.train``)."""
        return "jaxflock" if self.approach.per_drone else "brax"

    @property
    def networks(self) -> Callable:
        """The network factory of the run."""
        if self.network_factory is not None:
            return self.network_factory
        return MLPNetworks(self.policy_hidden_layer_sizes, self.value_hidden_layer_sizes)

    @property
    def unrolls_per_iteration(self) -> int:
        return self.batch_size * self.num_minibatches // self.num_envs

    @property
    def drone_steps_per_iteration(self) -> int:
        return self.unrolls_per_iteration * self.unroll_length * self.num_envs * (self.n_drones - 1)

    @property
    def num_iterations(self) -> int:
        return max(1, -(-self.num_timesteps // self.drone_steps_per_iteration))

    def rl_config(self) -> training_env.RLConfig:
        return training_env.RLConfig(
            approach=self.approach,
            random_starts=self.random_starts,
            episode_length=self.episode_length,
            reward_scaling=self.reward_scaling,
            reward=self.reward,
            truncation=self.truncation,
            path_end=self.path_end,
        )

    def to_json(self) -> dict:
        """The recorded form: names for the values, every other field as it is."""
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        data["approach"] = self.approach.name
        data["reward"] = rewards.name_of(self.reward, "reward")
        data["truncation"] = rewards.name_of(self.truncation, "truncation")
        data["rules"] = self.rules.record  # every field: a record keeps its meaning when a default changes
        del data["network_factory"]
        if isinstance(self.network_factory, MLPNetworks):  # sizes are in the two fields
            data["network"] = f"{MLP_RECORD}:{self.network_factory.activation}"
        elif self.network_factory is not None:
            data["network"] = factory_name(self.network_factory)
        for name, default in _WRITTEN_WHEN_SET.items():
            if data[name] == default:
                del data[name]
        return data

    @classmethod
    def from_json(cls, data: dict) -> "PPOConfig":
        """The configuration a record states (a user's network factory, recorded
        by name, is not rebuilt; an MLP of another activation is). A record
        without rules, or naming them as before SPEC 3.3's amendment, ran with
        obstacles-only avoidance (:meth:`~jaxflock.sim.rules.Rules.from_record`)."""
        data = dict(data)
        network = data.pop("network", None)
        known = {f.name for f in dataclasses.fields(cls)} - {"network_factory"}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}")
        data["rules"] = Rules.from_record(data.get("rules"))
        mlp = recorded_mlp(
            network, data.get("policy_hidden_layer_sizes", (64, 64)), data.get("value_hidden_layer_sizes", (64, 64))
        )
        if network is not None and mlp is None:
            raise ValueError(f"the record names network factory {network!r}: build the PPOConfig with it")
        if network is not None:
            data["network_factory"] = mlp
        return cls(**data)


def config_json(cfg: PPOConfig, trainer: str = "jaxflock") -> dict:
    """The run's record (``config.json``): the configuration, the trainer and the sizes."""
    spec = cfg.approach
    return dict(cfg.to_json(), trainer=trainer, obs_size=spec.obs_size, action_size=spec.action_size)
