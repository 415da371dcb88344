"""The JAX flocking environment, the runner: scenes and paths in, jitted
rollouts out (device parameters are built by :mod:`jaxflock.sim.params`, per-step
metrics by :mod:`jaxflock.sim.metrics`).

``FlockEnv(scene, path)`` holds one swarm; ``FlockEnv(scenes, path)`` with a
list of scenes holds E swarms, one per scene, stepped together by one
``jax.vmap`` of :func:`jaxflock.sim.dynamics.step` (the only place batching
happens). Rollouts run as ``lax.scan`` over fixed-size chunks of steps, with
no Python in the loop; a chunk is timed around the whole scan (so
``update_ms`` per step is chunk time / steps / drones updated).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..sim import dynamics, update
from ..sim.dynamics import SwarmState
from ..sim.metrics import Rollout, StepMetrics, step_metrics
from ..sim.params import DEFAULT_CELL_SIZE, build_params
from ..sim.paths import LeaderPath
from ..sim.rules import DEFAULT, Rules
from ..sim.scene import Scene
from . import function_checks
from .policies import steering


class NeighbourOverflowError(RuntimeError):
    """A neighbour list or cell held more drones than its capacity."""


# ======================================================================== env
class FlockEnv:
    """The leader-based flocking environment of SPEC 3, in JAX.

    Args:
      scene: a :class:`Scene`, or a list of scenes for a batch of E swarms.
      path: a shipped path name, a path file, or a :class:`LeaderPath`
        (one for all scenes, or a list, one per scene).
      cell_size: broadphase cell edge (world units).
      num_envs: with one scene, run this many copies of it that share its
        parameters (no per-environment copy of the obstacle grid).
      neighbour_list: neighbour lists instead of all pairs (default: above
        ``jaxflock.sim.neighbours.LIST_ABOVE`` drones). Their capacity is sized
        on the start layout; ``rollout`` grows it when a swarm crowds.
      step_kernel: step with the CPU step kernel (:mod:`jaxflock.native.step_kernel`:
        faster, the same in distribution, not bit for bit the JAX step; off by
        default, and recorded by every command that runs it).
      rules: the rule set, a :class:`~jaxflock.sim.rules.Rules` (default SPEC 3's;
        ``Rules.paper()`` SPEC 7's: box contacts, one-sided, sequential): the
        one place contacts, the update and avoidance are chosen.

    Example::

        scene = jaxflock.Scene.reference(obstacles=750)
        env = jaxflock.FlockEnv(scene, path="test")
        state = env.reset()
        state, kinds = env.step(state, jaxflock.BoidsPolicy.option(4))
        run = env.rollout(jaxflock.BoidsPolicy.option(4))
        run.per_env()[0]["alive_end"]
    """

    def __init__(
        self,
        scene,
        path="test",
        cell_size: float = DEFAULT_CELL_SIZE,
        num_envs: int | None = None,
        neighbour_list: bool | None = None,
        step_kernel: bool = False,
        rules: Rules = DEFAULT,
    ):
        if isinstance(scene, Scene):
            self.scenes = [scene]
            per_env_params = False
        else:
            self.scenes = list(scene)
            per_env_params = True
            if num_envs is not None and num_envs != len(self.scenes):
                raise ValueError(f"num_envs={num_envs} but {len(self.scenes)} scenes were given")
        if num_envs is not None and (isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1):
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if isinstance(path, (list, tuple)):
            self.paths = [LeaderPath.load(p) for p in path]
        else:
            self.paths = [LeaderPath.load(path)]
        self.params = build_params(
            self.scenes if per_env_params else scene,
            self.paths[0] if len(self.paths) == 1 else self.paths,
            cell_size,
            neighbour_list=neighbour_list,
            step_kernel=step_kernel,
            rules=rules,
        )
        self.num_envs = len(self.scenes) if per_env_params else num_envs
        #: 0 when every environment has its own params, None when they share one scene
        self.params_axis = 0 if per_env_params else None
        self.n_drones = self.scenes[0].n_drones
        self._compiled: dict = {}

    # ------------------------------------------------------------- basic API
    @property
    def batched(self) -> bool:
        return self.num_envs is not None

    def _vmap(self, fn: Callable, n_args: int) -> Callable:
        """fn(params, *args) for one swarm -> over the batch axis (the one place)."""
        if not self.batched:
            return fn
        return jax.vmap(fn, in_axes=(self.params_axis,) + (0,) * n_args)

    def reset(self, start_step=0) -> SwarmState:
        """Start state(s); ``start_step`` > 0 starts part-way along the path."""
        fn = self._cached("reset", lambda: jax.jit(self._vmap(dynamics.reset, 1)))
        steps = jnp.broadcast_to(jnp.asarray(start_step, jnp.int32), (self.num_envs,) if self.batched else ())
        return fn(self.params, steps)

    def step(self, state: SwarmState, policy, key: jax.Array | None = None) -> tuple[SwarmState, jax.Array]:
        """One step with a policy; returns the new state and the removal kinds."""
        key = jax.random.PRNGKey(0) if key is None else key
        function_checks.check_policy_value(policy)  # before jit reads it as arguments
        fn = self._cached(("step", type(policy)), lambda: jax.jit(self._policy_step_fn()))
        return fn(self.params, state, policy, self._keys(key))

    def step_directions(self, state: SwarmState, member_dirs: jax.Array) -> tuple[SwarmState, jax.Array]:
        """One step with given member directions [N, 3] (or [E, N, 3])."""

        def fixed(params, state, dirs):
            return update.advance(params, state, update.Directions(dirs))

        fn = self._cached("step_dirs", lambda: jax.jit(self._vmap(fixed, 2)))
        return fn(self.params, state, member_dirs)

    def _keys(self, key):
        return jax.random.split(key, self.num_envs) if self.batched else key

    def _cached(self, name, make):
        if name not in self._compiled:
            self._compiled[name] = make()
        return self._compiled[name]

    def _policy_step_fn(self):
        def one(params, state, policy, key):
            return update.advance(params, state, steering(policy, params, state, key))

        if not self.batched:
            return one
        return jax.vmap(one, in_axes=(self.params_axis, 0, None, 0))

    # ---------------------------------------------------------------- rollout
    def _chunk_fn(self, length: int, record: bool = False):
        one_step = self._policy_step_fn()
        metrics_fn = jax.vmap(step_metrics) if self.batched else step_metrics

        def chunk(params, state, policy, key, n_valid):
            """``length`` steps, of which the first ``n_valid`` run (the rest keep the state)."""

            def body(carry, i):
                s, k = carry
                k, sub = jax.random.split(k)
                run = i < n_valid
                # a step past n_valid runs on a state marked done, which the step leaves as it is
                # (cheaper than selecting between two whole states)
                held = s.replace(done=s.done | ~run)
                new, kinds = one_step(params, held, policy, self._keys(sub))
                new = new.replace(done=jnp.where(run, new.done, s.done))
                metrics = metrics_fn(held, new, kinds)
                if record:
                    metrics = (metrics, (new.pos, new.alive))
                return (new, k), metrics

            (state, key), metrics = jax.lax.scan(body, (state, key), jnp.arange(length))
            return state, key, metrics

        return jax.jit(chunk)

    # -------------------------------------------------------- neighbour lists
    def neighbour_overflow(self, state: SwarmState) -> bool:
        """Whether a neighbour list or cell of ``state`` overflowed (host check)."""
        return state.neighbours is not None and bool(np.any(np.asarray(state.neighbours.overflow)))

    def check(self, state: SwarmState) -> None:
        """Raise :class:`NeighbourOverflowError` if ``state``'s neighbour list
        overflowed (``rollout`` does this itself and resizes)."""
        if self.neighbour_overflow(state):
            nl = state.neighbours
            raise NeighbourOverflowError(
                f"a drone had {int(np.max(np.asarray(nl.max_count)))} neighbours (capacity "
                f"{self.params.list_spec.capacity}) or {int(np.max(np.asarray(nl.max_candidates)))} candidates "
                f"(budget {self.params.list_spec.budget}); use rollout(), which resizes"
            )

    def _grow_neighbour_list(self, state: SwarmState):
        nl = state.neighbours
        old = self.params.list_spec
        new = old.resized(int(np.max(np.asarray(nl.max_count))), int(np.max(np.asarray(nl.max_candidates))))
        sys.stderr.write(
            f"jaxflock: neighbour list capacity {old.capacity} (candidates {old.budget}) too small, "
            f"resized to {new.capacity} ({new.budget}) and reran the chunk\n"
        )
        self.params = self.params.replace(list_spec=new)
        self._compiled.clear()

    def refresh_neighbours(self, state: SwarmState) -> SwarmState:
        """``state`` with its neighbour list rebuilt under the current sizes."""
        if self.params.list_spec is None:
            return state

        def rebuilt(p, s):
            return dynamics.make_state(
                p, s.pos, s.dir, s.alive, s.yaw, s.pitch, s.t, s.removed_at, s.removal_kind
            ).replace(done=s.done)

        # list sizes are static: the cache is cleared when they change (_grow_neighbour_list)
        return self._cached("refresh", lambda: jax.jit(self._vmap(rebuilt, 1)))(self.params, state)

    def compile_chunk(self, policy, length: int, state: SwarmState, key: jax.Array, record: bool = False):
        """A compiled ``run(state, key, n_valid) -> (state, key, StepMetrics)``
        doing ``length`` steps under one ``lax.scan`` (the first ``n_valid``
        of them run; the rest leave the state as it is). Compiling happens
        here, ahead of any timing. With ``record`` the metrics come paired
        with the per-step positions and alive masks."""
        function_checks.check_policy_value(policy)
        fn = self._cached(("chunk", length, type(policy), record), lambda: self._chunk_fn(length, record))
        compiled = self._cached(
            ("compiled", length, type(policy), jax.tree_util.tree_structure(policy), state.pos.shape, record),
            lambda: fn.lower(self.params, state, policy, key, 0).compile(),
        )
        return lambda s, k, n_valid=length: compiled(self.params, s, policy, k, n_valid)

    def rollout(
        self,
        policy,
        steps: int | None = None,
        key: jax.Array | None = None,
        state: SwarmState | None = None,
        chunk: int = 250,
        progress: Callable[[int, int, float], None] | None = None,
        record_positions: bool = False,
    ) -> Rollout:
        """Run until every episode has ended (or ``steps`` steps).

        Args:
          policy: e.g. ``BoidsPolicy.option(4)``.
          steps: stop after this many steps (default: the longest path).
          key: PRNG key for stochastic policies (default: key 0).
          state: start state (default: ``reset()``).
          chunk: steps per jitted scan; each chunk is timed, compile excluded.
          progress: called after each chunk as ``progress(done, total, seconds)``.
          record_positions: also keep every step's positions and alive masks
            (``metrics["pos"]`` [S, (E,) N, 3], ``metrics["alive_mask"]``).
        """
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
        state = self.reset() if state is None else state
        key = jax.random.PRNGKey(0) if key is None else key
        total = int(max(len(p) for p in self.paths)) - int(np.min(np.asarray(state.t)))
        if steps is not None:
            if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
                raise ValueError(f"steps must be a positive integer, got {steps!r}")
            total = min(total, int(steps))
        total = max(total, 1)
        chunk = min(chunk, total)
        run_chunk = self.compile_chunk(policy, chunk, state, key, record_positions)
        records, seconds, tracks = [], [], []
        done_steps, elapsed = 0, 0.0
        while done_steps < total:
            t0 = time.perf_counter()
            before, key_before = state, key
            state, key, metrics = run_chunk(state, key, min(chunk, total - done_steps))
            jax.block_until_ready((state, metrics))
            dt = time.perf_counter() - t0
            if self.neighbour_overflow(state):
                # never silently truncated: grow the list and redo this chunk from its start
                self._grow_neighbour_list(state)
                state, key = self.refresh_neighbours(before), key_before
                run_chunk = self.compile_chunk(policy, chunk, state, key, record_positions)
                continue
            if record_positions:
                metrics, (pos, alive_mask) = metrics
                tracks.append((np.asarray(pos), np.asarray(alive_mask)))
            seconds.append(dt)
            elapsed += dt
            records.append(jax.device_get(metrics))
            done_steps += chunk
            if progress is not None:
                progress(min(done_steps, total), total, elapsed)
            if bool(np.all(np.asarray(state.done))):
                break
        stacked = {
            f.name: np.concatenate([getattr(r, f.name) for r in records])[:total]
            for f in dataclasses.fields(StepMetrics)
        }
        if record_positions:
            stacked["pos"] = np.concatenate([t[0] for t in tracks])[:total]
            stacked["alive_mask"] = np.concatenate([t[1] for t in tracks])[:total]
        return Rollout(stacked, state, chunk, np.asarray(seconds), self.n_drones)
