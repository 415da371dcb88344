"""One typed check of a setting, shared by the command line, the TOML recipes,
the path and model files and the Python API.

Every check takes the name the user knows the setting by (``--entropy-cost``,
``entropy_cost``, ``experiment file 'x.toml': entropy_cost``) and the value,
and returns the value in its one accepted type or raises a
:class:`SettingError` (a ``ValueError``) whose message is one line naming
both. The command line parses text with :func:`flag`, which hands the parsed
number to the same check the dataclasses run, so a flag and a recipe key are
held to the same rule.

Why not a validation library (pydantic, attrs validators, beartype): the
checked values live in frozen dataclasses, ``flax.struct`` pytrees, argparse
types and JSON files, and each error must be one line naming the user's
spelling of the setting (a flag, a recipe key, a file); a library would need
an adapter per place and a rewrite of its messages, which is as long as these
few functions. What they add over ``isinstance``: a bool is never a number,
floats must be finite, integers stay within what JAX's int32 shapes and
counters hold, and ``3.0`` counts as the integer 3 only where text was
parsed.
"""

from __future__ import annotations

import math
import numbers
from typing import Callable, Iterable

#: The largest count a shape or a step counter may take (int32, JAX's default).
MAX_COUNT = 2**31 - 1
#: Seeds go through ``jax.random.PRNGKey``, which keeps 32 bits: ``PRNGKey(2**32)``
#: equals ``PRNGKey(0)``, so larger seeds are refused rather than aliased.
MAX_SEED = 2**32 - 1


class SettingError(ValueError):
    """A setting with a bad value; the message names the setting and the value."""


def _shown(value) -> str:
    if isinstance(value, float):
        return repr(value)
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def integer(name: str, value, minimum: int | None = 0, maximum: int | None = MAX_COUNT) -> int:
    """``value`` as an int in ``[minimum, maximum]`` (numpy integers accepted;
    bools, floats and strings refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        if isinstance(value, float) and value.is_integer() and maximum is not None and abs(value) > maximum:
            raise SettingError(f"{name} must be an integer <= {_bound(maximum)}, got {_shown(value)}")
        raise SettingError(f"{name} must be an integer, got {_shown(value)}")
    value = int(value)
    if minimum == 1 and value < 1:
        raise SettingError(f"{name} must be a positive integer, got {value}")
    _in_range(name, value, minimum, maximum)
    return value


def number(
    name: str,
    value,
    minimum: float | None = None,
    maximum: float | None = None,
    *,
    above: float | None = None,
    below: float | None = None,
) -> float:
    """``value`` as a finite float with ``minimum <= value <= maximum`` and
    ``above < value < below`` (each bound optional; bools and strings refused)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise SettingError(f"{name} must be a number, got {_shown(value)}")
    try:
        v = float(value)
    except OverflowError:  # an int beyond float's range
        raise SettingError(f"{name} must be a finite number, got {_shown(value)}") from None
    if not math.isfinite(v):
        raise SettingError(f"{name} must be a finite number, got {_shown(value)}")
    if above is not None and not v > above:
        raise SettingError(f"{name} must be > {_bound(above)}, got {_shown(value)}")
    if below is not None and not v < below:
        raise SettingError(f"{name} must be < {_bound(below)}, got {_shown(value)}")
    _in_range(name, v, minimum, maximum)
    return v


def positive(name: str, value) -> float:
    """A finite number > 0."""
    return number(name, value, above=0.0)


def fraction(name: str, value) -> float:
    """A finite number in [0, 1]."""
    return number(name, value, 0.0, 1.0)


def boolean(name: str, value) -> bool:
    """``value`` if it is a bool (``"no"``, 0 and 1 are refused: they are not)."""
    if not isinstance(value, bool):
        raise SettingError(f"{name} must be true or false, got {_shown(value)}")
    return value


def seed(name: str, value) -> int:
    """A seed: an integer in ``0 .. 2**32 - 1``."""
    return integer(name, value, 0, MAX_SEED)


#: The widest hidden layer (a 2**16 x 2**16 float32 matrix is 16 GiB already).
MAX_WIDTH = 2**16


def sizes(name: str, value) -> tuple[int, ...]:
    """A non-empty list of positive integers (hidden layer widths), each at most MAX_WIDTH."""
    if isinstance(value, (str, bytes, set, frozenset)) or not isinstance(value, Iterable):  # a set has no order
        raise SettingError(f"{name} must be a list of positive integers, got {_shown(value)}")
    out = tuple(value)
    if not out or any(isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1 for v in out):
        raise SettingError(f"{name} must be a non-empty list of positive integers, got {_shown(list(out))}")
    if max(out) > MAX_WIDTH:
        raise SettingError(f"{name} must hold widths of at most {MAX_WIDTH}, got {_shown(list(out))}")
    return tuple(int(v) for v in out)


def choice(name: str, value, options: Iterable[str]) -> str:
    options = tuple(options)
    if value not in options:
        raise SettingError(f"{name} must be one of {', '.join(options)}, got {_shown(value)}")
    return value


def optional(check: Callable) -> Callable:
    """``check`` that also lets None through."""

    def run(name, value):
        return None if value is None else check(name, value)

    return run


def _bound(x) -> str:
    return str(x) if isinstance(x, int) else f"{x:g}"


def _in_range(name: str, v, minimum, maximum) -> None:
    if minimum is not None and v < minimum:
        raise SettingError(f"{name} must be >= {_bound(minimum)}, got {_shown(v)}")
    if maximum is not None and v > maximum:
        raise SettingError(f"{name} must be <= {_bound(maximum)}, got {_shown(v)}")


# ----------------------------------------------------------- text (the CLI)
def parse_number(name: str, text: str):
    """Text as an int when it is a whole number (``"3"``, ``"2e6"``, ``"-0"``),
    else a float; non-numbers refused. Finiteness and range are the check's."""
    stripped = text.strip()
    try:
        return int(stripped)
    except ValueError:
        pass
    try:
        v = float(stripped)
    except ValueError:
        raise SettingError(f"{name} must be a number, got {text!r}") from None
    if math.isfinite(v) and v.is_integer() and abs(v) <= 2**53:  # beyond, a float is no exact integer
        return int(v)
    return v


def flag(name: str, check: Callable, **bounds) -> Callable[[str], object]:
    """An argparse ``type`` for flag ``name``: parse the text with
    :func:`parse_number`, then run ``check(name, value, **bounds)``; a float
    given to an integer check is refused by the check itself."""
    import argparse

    def parse(text: str):
        value = None
        try:
            value = parse_number(name, text)
            return check(name, value, **bounds)
        except SettingError as err:
            # the message shows what was typed, not the number it was parsed to
            message = str(err).replace(f"got {_shown(value)}", f"got {text!r}", 1)
            raise argparse.ArgumentTypeError(message) from None

    parse.__name__ = name.lstrip("-").replace("-", "_")
    return parse
