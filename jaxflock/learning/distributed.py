"""Training across processes: JAX's multi-controller runtime (``jax.distributed``).

Every process runs the same program on its own devices; the environments are
sharded over the devices of all processes (``ppo.device_mesh`` is global), and
XLA inserts the cross-process reductions of the gradient and the statistics
(CPU collectives go through gloo; GPUs use NCCL). Process 0 is the primary:
it alone writes the run directory (metrics, checkpoints, plots) and prints
progress; the others compute and take part in every collective.

How a process learns its place, in this order:

1. explicit settings (``jaxflock train --coordinator HOST:PORT
   --num-processes N --process-id K``);
2. JAX's own environment variables ``JAX_COORDINATOR_ADDRESS``,
   ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``;
3. with ``--distributed`` alone: whatever cluster ``jax.distributed``
   detects (SLURM, Open MPI, ...).

Without any of them training stays in one process, as before.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np

ENV_VARS = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


class DistributedError(ValueError):
    """Bad or inconsistent multi-process settings (the message names them)."""


@dataclasses.dataclass(frozen=True)
class DistributedConfig:
    """Where this process sits in a multi-process run.

    Attributes:
      coordinator: ``host:port`` of process 0's coordination service.
      num_processes: processes in the run (>= 1).
      process_id: this process, 0 .. num_processes - 1.
      auto: no explicit settings: let ``jax.distributed`` detect the cluster.
    """

    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    auto: bool = False

    def describe(self) -> str:
        if self.coordinator is None:
            return "the cluster jax.distributed detects"
        return f"process {self.process_id} of {self.num_processes} at coordinator {self.coordinator}"

    @property
    def explicit(self) -> bool:
        """Any of coordinator, num_processes, process_id given."""
        return any(v is not None for v in (self.coordinator, self.num_processes, self.process_id))

    @property
    def requested(self) -> bool:
        return self.auto or self.explicit

    def check(self) -> "DistributedConfig":
        if not self.explicit:  # nothing asked, or auto-detection left to jax
            return self
        missing = [
            name
            for name, v in (
                ("coordinator", self.coordinator),
                ("num_processes", self.num_processes),
                ("process_id", self.process_id),
            )
            if v is None
        ]
        if missing:
            raise DistributedError(
                f"a multi-process run needs coordinator, num_processes and process_id; missing {', '.join(missing)}"
            )
        host, sep, port = str(self.coordinator).rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise DistributedError(f"coordinator must be HOST:PORT, got {self.coordinator!r}")
        if isinstance(self.num_processes, bool) or not isinstance(self.num_processes, int) or self.num_processes < 1:
            raise DistributedError(f"num_processes must be a positive integer, got {self.num_processes!r}")
        if (
            isinstance(self.process_id, bool)
            or not isinstance(self.process_id, int)
            or not 0 <= self.process_id < self.num_processes
        ):
            raise DistributedError(f"process_id must be in 0..{self.num_processes - 1}, got {self.process_id!r}")
        return self


def from_environment(environ=None) -> DistributedConfig:
    """Settings from ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
    ``JAX_PROCESS_ID`` (all unset: nothing requested)."""
    environ = os.environ if environ is None else environ
    values = {k: environ.get(k) for k in ENV_VARS}
    if all(v is None for v in values.values()):
        return DistributedConfig()

    def integer(name):
        v = values[name]
        if v is None:
            return None
        try:
            return int(v)
        except ValueError:
            raise DistributedError(f"{name} must be an integer, got {v!r}") from None

    return DistributedConfig(
        values["JAX_COORDINATOR_ADDRESS"], integer("JAX_NUM_PROCESSES"), integer("JAX_PROCESS_ID")
    ).check()


def initialize(config: DistributedConfig, timeout_s: int = 300, log=None) -> bool:
    """Join the run described by ``config`` (before any other JAX work).

    Returns whether a multi-process runtime was started. One process
    (``num_processes == 1``) starts nothing. ``log(line)`` hears that this
    process is waiting for the others (up to ``timeout_s``).
    """
    config = config.check()
    if not config.requested or config.num_processes == 1:
        return False
    if jax.distributed.is_initialized():
        return True
    if config.auto and config.coordinator is None and not _cluster_detected():
        raise DistributedError(
            "--distributed found no cluster to join (no SLURM, Open MPI or other environment "
            "jax.distributed detects); give --coordinator, --num-processes and --process-id"
        )
    # CPU devices of different processes exchange data through gloo (the default has no collectives)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if log is not None:
        log(f"joining a multi-process run as {config.describe()} (waiting up to {timeout_s} s for the others)")
    try:
        if config.auto and config.coordinator is None:
            jax.distributed.initialize(initialization_timeout=timeout_s)
        else:
            jax.distributed.initialize(
                coordinator_address=config.coordinator,
                num_processes=config.num_processes,
                process_id=config.process_id,
                initialization_timeout=timeout_s,
            )
    except (RuntimeError, ValueError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise DistributedError(f"could not join the multi-process run as {config.describe()}: {first}") from None
    return True


def _cluster_detected() -> bool:
    """Whether one of the cluster environments jax.distributed reads is present."""
    try:
        from jax._src.clusters import ClusterEnv

        return any(env.is_env_present() for env in ClusterEnv._cluster_types)
    except (ImportError, AttributeError):  # a private API: when it moves, let jax decide
        return True


def is_primary() -> bool:
    """Whether this process writes the run's files (process 0)."""
    return jax.process_index() == 0


def multi_process() -> bool:
    return jax.process_count() > 1


def global_array(x, sharding) -> jax.Array:
    """A global array with ``sharding`` from a value every process holds whole."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def to_host(tree):
    """Every leaf of ``tree`` as a whole numpy array, on every process.

    Arrays spread over other processes' devices are gathered (a collective:
    every process must call this at the same point).
    """
    if not multi_process():
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return np.asarray(x)
        if x.is_fully_replicated:
            return np.asarray(x.addressable_data(0))
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))

    return jax.tree_util.tree_map(one, tree)


def from_primary(tree):
    """Process 0's ``tree`` on every process (a collective)."""
    if not multi_process():
        return tree
    from jax.experimental import multihost_utils

    return multihost_utils.broadcast_one_to_all(tree)
