"""The :class:`Approach` value and its observation layout's :class:`Feature`:
what every approach is, checked where it is built (the approaches jaxflock
ships, and the registry of names, are :mod:`jaxflock.task.approaches`)."""

from __future__ import annotations

import dataclasses
import math
import numbers
import re
from typing import Callable

import jax
import numpy as np

from ..sim.dynamics import EnvParams, SwarmState

#: The widest action an approach may declare per drone (a policy's output layer is this wide).
MAX_ACTION_SIZE = 1024
#: The widest feature (a network's input layer is at least this wide).
MAX_FEATURE_SIZE = 2**16

#: What an approach's name may be: a command-line handle (``--approach NAME``) and a record's value.
NAME = re.compile(r"[A-Za-z][A-Za-z0-9_-]*")

FLOAT32_MAX = float(np.finfo(np.float32).max)


@dataclasses.dataclass(frozen=True)
class Feature:
    """One named slice of an observation row: ``size`` values (at least 1)."""

    name: str
    size: int
    meaning: str
    units: str

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"a feature needs a non-empty name, got {self.name!r}")
        size = self.size
        if isinstance(size, bool) or not isinstance(size, numbers.Integral) or not 1 <= size <= MAX_FEATURE_SIZE:
            raise ValueError(f"feature {self.name!r}: size must be an integer in 1..{MAX_FEATURE_SIZE}, got {size!r}")
        object.__setattr__(self, "size", int(size))
        for what in ("meaning", "units"):
            if not isinstance(getattr(self, what), str):
                raise ValueError(f"feature {self.name!r}: {what} must be a string, got {getattr(self, what)!r}")


@dataclasses.dataclass(frozen=True, repr=False, kw_only=True)
class Approach:
    """One way of steering the members.

    Attributes:
      name: CLI name.
      features: observation layout, in order.
      action_size: action width per drone (per swarm if not ``per_drone``).
      action_low, action_high: the action box.
      observe: ``(params, state) -> [N, obs]`` (or ``[1, obs]``).
      steer: ``(params, state, action) -> [N, 3]`` unit directions.
      per_drone: one observation/action per member, or one per swarm (a
        per-swarm approach trains through brax's own ``ppo.train``).
      truncation: an episode-end rule of this approach for learning,
        ``(params, state) -> bool`` (movement vector II's distance rule,
        SPEC 5), or None; it adds to the run's truncation.
    """

    name: str
    description: str
    features: tuple[Feature, ...]
    action_size: int
    action_low: float
    action_high: float
    observe: Callable[[EnvParams, SwarmState], jax.Array]
    steer: Callable[[EnvParams, SwarmState, jax.Array], jax.Array]
    per_drone: bool = True
    truncation: Callable[[EnvParams, SwarmState], jax.Array] | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"an approach needs a non-empty name, got {self.name!r}")
        if not NAME.fullmatch(self.name):
            # the name is a command-line handle and a record's value: "a:b" would read as options of "a"
            raise ValueError(
                f"approach name {self.name!r}: use letters, digits, '_' and '-', starting with a letter "
                "(':' starts options on the command line, '/' and spaces do not fit a handle)"
            )
        if not isinstance(self.description, str) or "\n" in self.description:
            raise ValueError(
                f"approach {self.name!r}: description must be a string of one line (it is a table row and "
                f"a --help line), got {self.description!r}"
            )
        try:  # once, so a generator is not consumed by the checks
            features = tuple(self.features)
        except TypeError:
            raise ValueError(f"approach {self.name!r}: features must be a sequence of Feature values") from None
        if not all(isinstance(f, Feature) for f in features):
            raise ValueError(f"approach {self.name!r}: features must be Feature values")
        names = [f.name for f in features]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"approach {self.name!r}: feature names must differ, {twice} appear twice")
        object.__setattr__(self, "features", features)
        size = self.action_size
        if isinstance(size, bool) or not isinstance(size, numbers.Integral) or not 1 <= size <= MAX_ACTION_SIZE:
            raise ValueError(
                f"approach {self.name!r}: action_size must be an integer in 1..{MAX_ACTION_SIZE}, got {size!r}"
            )
        object.__setattr__(self, "action_size", int(size))
        for what in ("action_low", "action_high"):
            v = getattr(self, what)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or math.isnan(v):
                raise ValueError(f"approach {self.name!r}: {what} must be a number, got {v!r}")
            object.__setattr__(self, what, float(v))
        lo, hi = self.action_low, self.action_high
        if not lo < hi:
            raise ValueError(
                f"approach {self.name!r}: the action box needs action_low < action_high, got [{lo!r}, {hi!r}]"
            )
        if math.isfinite(lo) and math.isfinite(hi) and hi - lo > FLOAT32_MAX:
            # a policy's actions are float32: lo + (u + 1) / 2 * (hi - lo) would be inf, then NaN
            raise ValueError(
                f"approach {self.name!r}: the action box [{lo:g}, {hi:g}] is wider than float32 holds; "
                "give a box of width below 3.4e38"
            )
        if not isinstance(self.per_drone, bool):
            raise ValueError(f"approach {self.name!r}: per_drone must be True or False, got {self.per_drone!r}")
        for what in ("observe", "steer"):
            if not callable(getattr(self, what)):
                raise ValueError(f"approach {self.name!r}: {what} must be a function")
        if self.truncation is not None and not callable(self.truncation):
            raise ValueError(f"approach {self.name!r}: truncation must be a function or None")

    def __repr__(self) -> str:
        return f"Approach({self.name!r}, obs {self.obs_size}, action {self.action_size})"

    def __str__(self) -> str:
        return self.name

    @property
    def obs_size(self) -> int:
        return sum(f.size for f in self.features)

    def slices(self) -> dict[str, slice]:
        out, at = {}, 0
        for f in self.features:
            out[f.name] = slice(at, at + f.size)
            at += f.size
        return out
