"""One step of one swarm under its rule set: the synchronous step of SPEC 3
(:mod:`jaxflock.sim.dynamics`) or the sequential update of SPEC 7
(:mod:`jaxflock.sim.sequential`), chosen by ``params.rules.update``.

Every stepper of the package (the environment, the learning environment,
the interop adapters) steps through :func:`advance`, so each follows the
rules its parameters were built with.
"""

from __future__ import annotations

from typing import Callable

import jax

from . import dynamics, sequential
from .dynamics import EnvParams, SwarmState


class Directions:
    """Member directions [N, 3] fixed before the step, as a steering (any
    state gives them); the sequential kernel takes them as they are."""

    def __init__(self, dirs: jax.Array):
        self.dirs = dirs

    def __call__(self, seen: SwarmState) -> jax.Array:
        return self.dirs

    def kernel_form(self, state: SwarmState):
        return None, self.dirs


def advance(params: EnvParams, state: SwarmState, steer: Callable[[SwarmState], jax.Array]):
    """One step: ``steer(state) -> [N, 3]`` gives the members' new directions
    from a state (row i for drone i).

    Synchronous rules call it once, on the snapshot; the sequential update
    calls it for each drone on the swarm as that drone sees it (or, with the
    step kernel, hands its ``kernel_form`` to the sequential kernel:
    :func:`jaxflock.sim.sequential.step`).
    Returns:
      The state at t + 1 and the removal kinds [N] int8 of this step.
    """
    if params.rules.update == "sequential":
        return sequential.step(params, state, steer)
    return dynamics.step(params, state, steer(state))
