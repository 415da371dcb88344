"""The one hook where the optional CPU kernels stand in for JAX code.

Four pieces of JAX code have a hand-written CPU kernel (XLA FFI custom
calls, built on first use with the machine's C++ compiler):

- the member part of a step, :func:`jaxflock.sim.dynamics.member_terms_reference`
  (:mod:`jaxflock.native.step_kernel`);
- the drones' loop of SPEC 7's sequential update,
  :func:`jaxflock.sim.sequential.step_reference`
  (:mod:`jaxflock.native.sequential_kernel`), for a steering it knows;
- movement vector I's nearest drones and obstacles,
  :func:`jaxflock.task.nearest.nearest_features_reference` (the same module);
- a brax network's apply, forward (and backward in PPO's SGD)
  (:mod:`jaxflock.native.mlp_kernel`).

Whether a kernel is asked for is a recorded setting of the run, never an
environment variable: the step kernel is the static field
``EnvParams.step_kernel`` (``FlockEnv(..., step_kernel=True)``, ``--step-kernel``,
``PPOConfig.step_kernel``), the SGD kernel ``PPOConfig.sgd_kernel``
(``--sgd-kernel``), and a trained policy runs its network in the kernel when
the step does. Where it is asked for, the kernel is used only where it
applies (float32, all-pairs swarms, one CPU device, built); every custom call
sits behind ``lax.platform_dependent``, so a program lowered for a GPU holds
none of them (tested with ``jax.export`` for CUDA) and runs the JAX code.

Every choice between a kernel and the JAX code is made here and nowhere else.
"""

from __future__ import annotations

from typing import Callable

import jax

from . import sequential_kernel, step_kernel


def member_terms(params, pos, vel, alive, moving, nl, reference: Callable, avoidance: str = "drones"):
    """Removal kinds [N] int8 and principle vectors [N, 5, 3] of one swarm
    under SPEC 3's contacts: ``reference()`` (the JAX code), or the step
    kernel where ``params.step_kernel`` asks for it and it applies (all pairs,
    no neighbour list ``nl``; ``avoidance`` of drones or of obstacles only, the
    two the kernel computes: building the params refuses the kernel for others)."""
    if nl is not None or not params.step_kernel:
        return reference()
    return step_kernel.member_terms(
        pos,
        vel,
        alive,
        moving,
        params.grid,
        params.centres,
        params.radii,
        params.drone_radius,
        params.perception_radius,
        reference=reference,
        avoidance=avoidance,
    )


def sequential_step(params, state, steer, leader_dir, angles, active, reference: Callable):
    """The drones' loop of a sequential step (new positions, directions, kinds
    and principle vectors): ``reference()``, or the sequential kernel where
    ``params.step_kernel`` asks for it and ``steer`` has a kernel form
    (``steer.kernel_form(state) -> (weights or None, directions or None)``)."""
    form = getattr(steer, "kernel_form", None) if params.step_kernel else None
    known = form(state) if form is not None else None
    if known is None:
        return reference()
    weights, fixed = known
    return sequential_kernel.sequential_step(
        state.pos,
        state.dir,
        state.alive,
        weights,
        fixed,
        leader_dir,
        angles,
        active,
        params.speed,
        params.grid,
        params.centres,
        params.radii,
        params.drone_radius,
        params.perception_radius,
        params.rules,
        reference=reference,
    )


def nearest_features(params, state, k_drones: int, k_obstacles: int, reference: Callable):
    """Movement vector I's nearest drones [N, k, 4] and obstacles [N, k, 4]:
    ``reference()``, or the step kernel's (equal bit for bit) where asked for."""
    if state.neighbours is not None or not params.step_kernel:
        return reference()
    return step_kernel.nearest_features(
        state.pos,
        state.alive,
        params.grid,
        params.centres,
        params.radii,
        params.drone_radius,
        params.perception_radius,
        k_drones,
        k_obstacles,
        reference=reference,
    )


def network_apply(network, normalizer, net_params, obs: jax.Array, enabled: bool, differentiable: bool = True):
    """brax's ``network.apply(normalizer, net_params, obs)``, or the SGD
    kernel's forward (and backward, if ``differentiable``) on CPU devices where
    ``enabled`` and it applies; the output shaped as brax's."""
    if not enabled:
        return network.apply(normalizer, net_params, obs)
    from . import mlp_kernel

    if not mlp_kernel.applies(net_params, obs):
        return network.apply(normalizer, net_params, obs)
    return jax.lax.platform_dependent(
        obs,
        cpu=lambda o: mlp_kernel.apply(network, normalizer, net_params, o, differentiable),
        default=lambda o: network.apply(normalizer, net_params, o),
    )


def policy_in_step(params, policy):
    """The policy as a step runs it: with the step kernel, a policy that has a
    kernel form (``with_kernel()``: a trained network's) runs in it too."""
    if params.step_kernel and hasattr(policy, "with_kernel"):
        return policy.with_kernel()
    return policy
