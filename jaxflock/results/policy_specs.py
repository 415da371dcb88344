"""Policies as the command line names them: ``boids:K``, ``weights:...``,
``formation[:gains]``, a shipped model, a model or run directory."""

from __future__ import annotations

import os

from ..task.policies import BOIDS_OPTIONS, BoidsPolicy, check_weights


def parse_policy(spec: str, approach: str | None = None):
    """A policy from its name on the command line.

    ``boids:1`` .. ``boids:4`` (SPEC 4), ``weights:a,b,c,d,e`` (fixed boids
    weights), ``formation`` or ``formation:name=value,...`` (the formation
    rule, :mod:`jaxflock.task.formation`), a shipped model's name (``weights_small``), an exported model
    directory or a training run directory.

    Raises:
      ValueError: naming the spec, for anything else.
    """
    text = str(spec).strip()
    kind, sep, rest = text.partition(":")
    if sep and kind == "boids":
        if rest not in {str(k) for k in BOIDS_OPTIONS}:
            raise ValueError(f"unknown boids option in {text!r}: use boids:1, boids:2, boids:3 or boids:4")
        return BoidsPolicy.option(int(rest))
    if sep and kind == "weights":
        try:
            values = [float(v) for v in rest.split(",")]
        except ValueError:
            raise ValueError(f"policy {text!r}: weights must be 5 comma-separated numbers") from None
        try:
            return BoidsPolicy.custom(check_weights(values))
        except ValueError as err:
            raise ValueError(f"policy {text!r}: {err}") from None
    if kind == "formation":
        from ..task.formation import Formation
        from ..task.policies import FormationPolicy

        try:
            return FormationPolicy.of(Formation.parse(rest) if sep else None)
        except ValueError as err:
            raise ValueError(f"policy {text!r}: {err}") from None
    from ..learning.shipped import load

    try:
        return load(text, approach=approach)
    except ValueError as err:
        if os.path.isdir(text):
            raise ValueError(f"policy {text!r} is not a training run: {err}") from None
        raise ValueError(
            f"unknown policy {text!r}: use boids:1..boids:4, weights:a,b,c,d,e, formation[:gains], a shipped model's "
            f"name or a training run directory ({err})"
        ) from None
