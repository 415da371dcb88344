"""How much memory a run will need, checked before it allocates: a run that
cannot fit is refused in one line naming the estimate, not killed by the
operating system minutes later.

The per-item costs are measured on the 2-core VM (``docs/speed.md``,
"Memory"): peak resident memory of ``jaxflock simulate`` and ``jaxflock
train`` at several sizes, less the process's base.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .neighbours import ListSpec

#: Swarms above this many drones use neighbour lists (``neighbours.LIST_ABOVE``,
#: repeated here so that this module, imported by ``scene``, imports no JAX;
#: a test checks that the two agree).
LIST_ABOVE = 150

#: A process with jax, a compiled step and its buffers (measured: 600 MiB).
BASE_BYTES = 600 * 2**20
#: Host scene and grid building, device centres, radii and cell lists.
BYTES_PER_OBSTACLE = 768
#: [N, N] offsets, distances and masks of one swarm, several copies (all pairs).
BYTES_PER_PAIR = 96
#: One slot of a drone's neighbour list (capacity + candidate budget), all its
#: copies in the compiled step: measured 8-16 B (20,000 and 50,000 drones at the
#: reference start, whose crowd sizes the list to 6,856 + 16,096 and 17,000 + 40,032
#: slots, peaked at 8.1 and 23 GB); the larger figure is used.
BYTES_PER_LIST_SLOT = 16
#: List slots per drone at the default start box, as a fraction of the swarm: the
#: start crowd puts about a third of the swarm within reach of a drone and 80 % in
#: its 27 cells (measured 1.15 N slots at N = 5,000, 20,000 and 50,000).
LIST_SLOTS_PER_DRONE = 1.15
#: One float of the training batch (observations, actions, log-probabilities,
#: rewards, masks), counted with its shuffled and per-minibatch copies.
BYTES_PER_BATCH_FLOAT = 4 * 4


class ResourceError(ValueError):
    """A run that will not fit in this machine's memory (the message names the estimate)."""


def estimate_memory(envs: int, drones: int, obstacles: int, scenes: int | None = None) -> int:
    """Bytes a rollout of ``envs`` swarms of ``drones`` through ``obstacles``
    obstacles will need, roughly, with ``scenes`` distinct scenes (default:
    one per environment). With neighbour lists (above
    ``LIST_ABOVE`` drones) the lists are counted as the default
    start box sizes them; :func:`check_list_fits` checks the sizes the start
    layout actually needs, once they are known."""
    scenes = envs if scenes is None else scenes
    if drones > LIST_ABOVE:
        per_drone = max(64 * BYTES_PER_PAIR, LIST_SLOTS_PER_DRONE * drones * BYTES_PER_LIST_SLOT)
    else:
        per_drone = drones * BYTES_PER_PAIR
    return int(BASE_BYTES + scenes * obstacles * BYTES_PER_OBSTACLE + envs * drones * (per_drone + 4096))


def list_memory(spec: "ListSpec", envs: int, drones: int) -> int:
    """Bytes of the neighbour lists of ``envs`` swarms of ``drones`` sized by ``spec``."""
    return int(BASE_BYTES + envs * drones * (spec.capacity + spec.budget) * BYTES_PER_LIST_SLOT)


def _refuse(what: str, need: int) -> None:
    from ..runtime import available_memory, format_bytes

    have = available_memory()
    if have is not None and need > have:
        raise ResourceError(
            f"{what} need about {format_bytes(need)} of memory; this machine has {format_bytes(have)} available"
        )


def _count(v) -> str:
    return f"{v:,}" if v < 10**15 else f"{float(v):.3g}"


def check_fits(envs: int, drones: int, obstacles: int, scenes: int | None = None) -> None:
    """Raise :class:`ResourceError` when :func:`estimate_memory` exceeds the
    memory available now, naming the estimate and the machine's memory."""
    _refuse(
        f"{_count(envs)} env(s) x {_count(drones)} drones x {_count(obstacles)} obstacles",
        estimate_memory(envs, drones, obstacles, scenes),
    )


def check_scene_fits(obstacles: int, scenes: int = 1) -> None:
    """Refuse obstacle fields that will not fit (before a host draws them)."""
    _refuse(
        f"{_count(scenes)} scene(s) of {_count(obstacles)} obstacles",
        BASE_BYTES + scenes * obstacles * BYTES_PER_OBSTACLE,
    )


def check_list_fits(spec: "ListSpec", envs: int, drones: int) -> None:
    """Refuse neighbour lists that will not fit (a crowded start of many drones
    makes them grow with the swarm: every drone has most others within reach)."""
    _refuse(
        f"{_count(envs)} env(s) x {_count(drones)} drones with neighbour lists of {spec.capacity:,} partners "
        f"and {spec.budget:,} candidates (sized on the start layout)",
        list_memory(spec, envs, drones),
    )


def train_memory(envs: int, drones: int, obstacles: int, rows: int, obs_size: int, action_size: int) -> int:
    """Bytes a training iteration needs: the rollout's environments plus its
    batch of ``rows`` drone-steps (observations, actions, log-probabilities,
    rewards, masks and their copies)."""
    floats = rows * (obs_size + 2 * action_size + 8)
    return estimate_memory(envs, drones, obstacles) + floats * BYTES_PER_BATCH_FLOAT


def check_train_fits(envs: int, drones: int, obstacles: int, rows: int, obs_size: int, action_size: int) -> None:
    _refuse(
        f"training {_count(envs)} env(s) x {_count(drones)} drones (batches of {_count(rows)} drone-steps)",
        train_memory(envs, drones, obstacles, rows, obs_size, action_size),
    )
