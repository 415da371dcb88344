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
import functools
import math
from typing import Callable

from .. import checks
from ..sim.rules import Rules
from ..sim.scene import MAX_TRAINING_SEED
from ..task import approaches
from . import rewards, training_env
from .networks import MLP_RECORD, MLPNetworks, factory_name, recorded_mlp
from .training_sets import TRAINING_SETS

#: Fields written to config.json only when not at these values, so every
#: configuration saved before they existed stays equal to itself: a record's
#: missing key means this value (``observation_statistics`` defaults to
#: ``"step"`` since 2026-12-22; a record without it ran ``"iteration"``).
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
#: What a record without a ``network`` key ran: brax's tanh policy, SiLU.
OLD_NETWORK_RECORD = f"{MLP_RECORD}:silu"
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
    if not isinstance(value, str) or value not in TRAINING_SETS:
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
    "observation_statistics": lambda n, v: None if v is None else checks.choice(n, v, OBSERVATION_STATISTICS),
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


#: The task's fields (:class:`~jaxflock.learning.training_env.RLConfig`): ``PPOConfig``
#: nests them as ``task`` and takes each as a keyword too (``PPOConfig(approach="vector1")``).
TASK_FIELDS = tuple(f.name for f in dataclasses.fields(training_env.RLConfig))
#: Task fields recorded only when not at their default (records from before they were settable).
_TASK_WRITTEN_WHEN_SET = ("min_remaining", "start_box")


@dataclasses.dataclass(frozen=True, kw_only=True)
class PPOConfig:
    """Everything a training run depends on (frozen; saved with checkpoints):
    the task it learns (``task``, one :class:`~jaxflock.learning.training_env.RLConfig`)
    and the algorithm's settings.

    The task's fields are also keywords of ``PPOConfig`` itself and read-only
    attributes of it: ``PPOConfig(approach="vector1", num_envs=64)`` is
    ``PPOConfig(task=RLConfig(approach="vector1"), num_envs=64)``, and
    ``dataclasses.replace(cfg, episode_length=500)`` changes the nested task.
    Their defaults are the task's own (one set).

    PPO hyperparameters are named as in ``brax.training.agents.ppo.train``;
    ``reward_scaling`` is brax's too: the trainer multiplies the task's rewards
    by it where it learns from them.

    Attributes (beyond brax's):
      task: the approach (a value, or a registered name, stored as its value),
        the reward and truncation functions (values or registered names;
        SPEC 5's by default), random starts, the episode's time limit and how
        the path's end ends it.
      network_factory: brax's ``network_factory(obs_size, action_size, ...)``;
        None: :class:`~jaxflock.learning.networks.MLPNetworks` of the two
        hidden-size fields.
      minibatch_unit, advantages, dead_rows, observation_statistics (and the
        task's ``path_end``): where the trainer may do as other PPOs do; each
        is a documented, tested option (docs/training.md, docs/peer_trainer.md).
        ``minibatch_unit``: ``"swarm"`` (whole swarm-trajectories) or
        ``"drone"`` (single drones' trajectories from all swarms).
        ``advantages``: ``"minibatch"`` (GAE in each minibatch's loss) or
        ``"rollout"`` (once per iteration, before SGD). ``dead_rows``: a
        removed member's rows ``"masked"`` or ``"kept"`` (zero rows counted
        until the episode ends). ``observation_statistics``: the normaliser
        learns every ``"step"`` before acting (the per-drone trainer's default
        since 2026-12-22, as Stable-Baselines3's ``VecNormalize``) or once per
        ``"iteration"`` (every run before, and what brax's ``ppo.train`` does:
        None resolves to it for the centralised approach, and ``"step"`` is
        refused there).
      rules: the rule set of the learning environment (a
        :class:`~jaxflock.sim.rules.Rules` or its name: ``default``, ``paper``).
      step_kernel, sgd_kernel: the CPU kernels (:mod:`jaxflock.native.kernels`): the
        same functions to float32 rounding, so another draw of the same recipe.
    """

    task: training_env.RLConfig = training_env.RLConfig()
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
    policy_hidden_layer_sizes: tuple[int, ...] = (64, 64)
    value_hidden_layer_sizes: tuple[int, ...] = (64, 64)
    random_fields: bool = False
    n_drones: int = 30
    seed: int = 0
    sgd_kernel: bool = False
    step_kernel: bool = False
    network_factory: Callable | None = None
    minibatch_unit: str = "swarm"
    advantages: str = "minibatch"
    rules: Rules | str = "default"
    dead_rows: str = "masked"
    observation_statistics: str | None = None

    @classmethod
    def setting_names(cls) -> tuple[str, ...]:
        """The flat names a recipe, a flag or a record gives (the task's fields
        and the algorithm's), as :meth:`to_json` writes them."""
        own = tuple(f.name for f in dataclasses.fields(cls) if f.name not in ("task", "network_factory"))
        return TASK_FIELDS + own

    # the task's fields, read through the config (their one definition is the task's)
    approach = property(lambda self: self.task.approach)
    reward = property(lambda self: self.task.reward)
    truncation = property(lambda self: self.task.truncation)
    random_starts = property(lambda self: self.task.random_starts)
    episode_length = property(lambda self: self.task.episode_length)
    path_end = property(lambda self: self.task.path_end)

    def __post_init__(self):
        if not isinstance(self.task, training_env.RLConfig):
            raise ValueError(f"task must be a jaxflock.learning.training_env.RLConfig, got {self.task!r}")
        spec = self.approach
        registered = approaches.APPROACHES.get(spec.name)
        if registered is not None and registered != spec:
            # a run records the approach by name: loading it would fly the registered one
            shipped = spec.name in approaches.SHIPPED
            fix = "give yours its own (Approach(name=...))" + (
                "" if shipped else ", or point the name at it (register_approach(value, replace=True))"
            )
            raise ValueError(
                f"approach {spec.name!r} is the name of {'a shipped' if shipped else 'a registered'} approach "
                f"and this value differs from it; a run records the name, so {fix}"
            )
        if not (math.isfinite(spec.action_low) and math.isfinite(spec.action_high)):
            raise ValueError(
                f"approach {spec.name!r} has an unbounded action box [{spec.action_low:g}, {spec.action_high:g}]: "
                "a policy's squashed output cannot cover it; pick another approach"
            )
        _count("episode_length", self.episode_length)  # the trainer needs a time limit; the task allows none (0)
        if self.network_factory is not None and not callable(self.network_factory):
            raise ValueError(f"network_factory must be a function, got {self.network_factory!r}")
        for name, check in FIELD_CHECKS.items():
            if name not in TASK_FIELDS:
                object.__setattr__(self, name, check(name, getattr(self, name)))
        if isinstance(self.network_factory, MLPNetworks):
            self._take_mlp_sizes(self.network_factory)
        if self.observation_statistics is None:
            object.__setattr__(self, "observation_statistics", "step" if spec.per_drone else "iteration")
        if self.observation_statistics == "step" and not spec.per_drone:
            raise ValueError(
                f"observation_statistics='step' is for the per-drone trainer: approach {spec.name!r} trains "
                "through brax's own ppo.train, which updates its normaliser once per iteration"
            )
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
        without the factory; the default kind (SiLU, Gaussian) is kept as None."""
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
        if net == MLPNetworks(net.policy_hidden, net.value_hidden):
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

    def to_json(self) -> dict:
        """The recorded form, flat (:meth:`setting_names`): names for the values,
        every other field as it is."""
        task = {f.name: getattr(self.task, f.name) for f in dataclasses.fields(self.task)}
        task["approach"] = self.approach.name
        task["reward"] = rewards.name_of(self.reward, "reward")
        task["truncation"] = rewards.name_of(self.truncation, "truncation")
        default_task = training_env.RLConfig()
        for name in _TASK_WRITTEN_WHEN_SET:
            if task[name] == getattr(default_task, name):
                del task[name]
        data = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "task"}
        data = {**task, **data}
        data["rules"] = self.rules.record  # every field: a record keeps its meaning when a default changes
        del data["network_factory"]
        net = self.networks
        if isinstance(net, MLPNetworks):  # sizes are in the two fields; no key: brax's tanh SiLU MLP
            if net.record != OLD_NETWORK_RECORD:
                data["network"] = net.record
        else:
            data["network"] = factory_name(net)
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
        if not isinstance(data, dict):
            raise ValueError(f"a record is a dict of settings (config.json), got {type(data).__name__}")
        data = dict(data)
        for written in ("trainer", "obs_size", "action_size"):  # config_json's, derived from the rest
            data.pop(written, None)
        network = data.pop("network", None)
        unknown = set(data) - set(cls.setting_names())
        if unknown:
            raise ValueError(f"unknown config keys {sorted(unknown)}")
        data["rules"] = Rules.from_record(data.get("rules"))
        for name, value in _WRITTEN_WHEN_SET.items():
            data.setdefault(name, value)  # a missing key: what ran before the field existed
        if isinstance(data.get("start_box"), list):
            data["start_box"] = tuple(data["start_box"])
        mlp = recorded_mlp(
            network, data.get("policy_hidden_layer_sizes", (64, 64)), data.get("value_hidden_layer_sizes", (64, 64))
        )
        if network is not None and mlp is None:
            raise ValueError(f"the record names network factory {network!r}: build the PPOConfig with it")
        data["network_factory"] = mlp
        return cls(**data)


_dataclass_init = PPOConfig.__init__


@functools.wraps(_dataclass_init)
def _init(self, **settings):
    # a task field given on its own goes into the nested task (on top of ``task=`` if given too)
    given = {k: settings.pop(k) for k in TASK_FIELDS if k in settings}
    if "episode_length" in given:  # the trainer's rule first: the task alone allows 0 (no limit)
        _count("episode_length", given["episode_length"])
    if given:
        task = settings.get("task", training_env.RLConfig())
        if not isinstance(task, training_env.RLConfig):
            raise ValueError(f"task must be a jaxflock.learning.training_env.RLConfig, got {task!r}")
        settings["task"] = dataclasses.replace(task, **given)
    _dataclass_init(self, **settings)


PPOConfig.__init__ = _init


def record_defaults() -> dict:
    """What a record's missing key means: every recorded field at its default."""
    defaults = PPOConfig().to_json()
    defaults.update(_WRITTEN_WHEN_SET)
    defaults["network"] = OLD_NETWORK_RECORD
    task = training_env.RLConfig()
    defaults.update({name: getattr(task, name) for name in _TASK_WRITTEN_WHEN_SET})
    return defaults


def config_json(cfg: PPOConfig, trainer: str = "jaxflock") -> dict:
    """The run's record (``config.json``): the configuration, the trainer and the sizes."""
    spec = cfg.approach
    return dict(cfg.to_json(), trainer=trainer, obs_size=spec.obs_size, action_size=spec.action_size)
