"""Per-step metrics of a rollout (SPEC 6) and the paper's numbers per environment.

:func:`step_metrics` runs inside the jitted rollout, once per step;
:class:`Rollout` holds what a rollout recorded, on the host, and turns it into
the paper's numbers (:meth:`Rollout.per_env`). Suites, intervals and tables
over many rollouts are :mod:`jaxflock.results.evaluation`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from . import dynamics
from .dynamics import SwarmState


@struct.dataclass
class StepMetrics:
    """Per-step metrics of one swarm (scalars; stacked over steps by a scan).

    Attributes:
      active: the step happened (the episode had not ended before it).
      updated: drones alive before the step (the ones updated).
      alive: drones alive after the step, of N, leader included.
      members_alive: members alive after the step.
      removed: [4] drones removed in this step, by kind (index 0 unused).
      leader_distance: mean |p_L - p_i| over alive members after the step
        (0 when no member is alive; see ``members_alive``).
      done: the episode has ended after this step.
    """

    active: jax.Array
    updated: jax.Array
    alive: jax.Array
    members_alive: jax.Array
    removed: jax.Array
    leader_distance: jax.Array
    done: jax.Array


def step_metrics(before: SwarmState, after: SwarmState, kinds: jax.Array) -> StepMetrics:
    mean, n_m = dynamics.mean_leader_distance(after)
    return StepMetrics(
        active=~before.done,
        updated=jnp.sum(before.alive).astype(jnp.int32),
        alive=jnp.sum(after.alive).astype(jnp.int32),
        members_alive=n_m.astype(jnp.int32),
        removed=jnp.stack([jnp.sum(kinds == k) for k in range(4)]).astype(jnp.int32),
        leader_distance=mean,
        done=after.done,
    )


@dataclasses.dataclass
class Rollout:
    """What a rollout recorded (numpy, host-side).

    Per-step arrays have shape [S] for one swarm or [S, E] for a batch
    (``removed``: [S, 4] or [S, E, 4]). ``chunk_seconds`` is the wall time
    of each timed chunk of ``chunk`` steps, compile time excluded.
    """

    metrics: dict[str, np.ndarray]
    final_state: SwarmState
    chunk: int
    chunk_seconds: np.ndarray
    n_drones: int

    @property
    def batched(self) -> bool:
        return self.metrics["alive"].ndim == 2

    def update_ms_per_step(self) -> np.ndarray:
        """[S] ms per drone update at each step (chunk time / steps / drones
        updated in all environments); NaN on steps where nothing ran."""
        updated = self.metrics["updated"] * self.metrics["active"]
        if self.batched:
            updated = updated.sum(axis=1)
        per_step = np.repeat(self.chunk_seconds / self.chunk, self.chunk)[: updated.shape[0]]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(updated > 0, 1e3 * per_step / updated, np.nan)

    def per_env(self) -> list[dict]:
        """The paper's numbers for each environment (SPEC 6)."""
        m = {k: (v if self.batched else v[:, None, ...]) for k, v in self.metrics.items()}
        ms = self.update_ms_per_step()
        leader_alive = np.asarray(self.final_state.alive).reshape(-1, self.n_drones)[:, 0]
        out = []
        for e in range(m["alive"].shape[1]):
            active = m["active"][:, e].astype(bool)
            steps = int(active.sum())
            with_members = active & (m["members_alive"][:, e] > 0)
            dist = m["leader_distance"][:, e][with_members]
            removed = m["removed"][:, e][active].sum(axis=0)
            alive_end = int(m["alive"][:, e][active][-1]) if steps else self.n_drones
            out.append(
                {
                    "steps": steps,
                    "alive_end": alive_end,
                    "update_ms": float(np.nanmean(ms[active])) if steps else None,
                    "mean_leader_distance": float(dist.mean()) if dist.size else None,
                    "collisions": {name: int(removed[k]) for k, name in enumerate(dynamics.KIND_NAMES) if k},
                    "leader_removed": not bool(leader_alive[e]),
                }
            )
        return out
