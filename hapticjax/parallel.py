"""Data parallelism: the episode batch sharded over every device, parameters replicated.

Training code marks the batch axis of its rollout state with `shard_batch`; inside `jax.jit` that is a
sharding constraint on a Mesh over all devices (axis "batch"), and XLA's SPMD partitioner splits the
rollout, the losses and the backward pass across devices, with the gradient reduction (an all-reduce)
inserted where the batch is summed. Parameters carry no constraint and stay replicated. On one device
the constraint is skipped, so the single-device program is unchanged. Randomness is drawn per episode
from keys that do not depend on the device count, so results differ only by floating-point reduction
order.

Multi-host (several processes, one or more devices each; docs/performance.md "Beyond one machine"):
`initialize_distributed()` joins the run its environment describes (HAPTICJAX_COORDINATOR,
HAPTICJAX_NUM_PROCESSES, HAPTICJAX_PROCESS_ID; or jax's own JAX_COORDINATOR_ADDRESS or cluster
auto-detection, e.g. a multi-task SLURM job); then `jax.devices()` spans every process and the same Mesh
covers them. Every process runs the same program on the same (replicated) inputs: the rollout keys are
identical everywhere, so each process computes exactly its devices' share of the episode batch and the
gradient all-reduce crosses processes. Parameters and metrics come out replicated. `from_primary`
makes host-side state (pre-trained or restored parameters, the table) process 0's on every process, and
`is_primary` says which process writes files.
"""

from __future__ import annotations

import functools
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "batch"


COORDINATOR_ENV, NUM_PROCESSES_ENV, PROCESS_ID_ENV = ("HAPTICJAX_COORDINATOR", "HAPTICJAX_NUM_PROCESSES",
                                                     "HAPTICJAX_PROCESS_ID")


class DistributedConfigError(ValueError):
    """The multi-process environment variables are incomplete or malformed."""


def distributed_options(environ=None) -> dict | None:
    """The keyword arguments of `jax.distributed.initialize` that `environ` (default os.environ) asks
    for: None for a single-process run, {} to let jax detect the cluster (JAX_COORDINATOR_ADDRESS, or a
    SLURM job of several tasks). Raises DistributedConfigError for an incomplete HAPTICJAX_* set."""
    env = os.environ if environ is None else environ
    names = (COORDINATOR_ENV, NUM_PROCESSES_ENV, PROCESS_ID_ENV)
    given = [n for n in names if env.get(n, "").strip()]
    if given:
        if len(given) < len(names):
            raise DistributedConfigError(f"multi-process run: set all of {', '.join(names)} "
                                         f"(missing {', '.join(n for n in names if n not in given)})")
        try:
            num, pid = int(env[NUM_PROCESSES_ENV]), int(env[PROCESS_ID_ENV])
        except ValueError:
            raise DistributedConfigError(f"{NUM_PROCESSES_ENV} and {PROCESS_ID_ENV} must be integers") from None
        if num < 1 or not 0 <= pid < num:
            raise DistributedConfigError(f"{PROCESS_ID_ENV}={pid} must lie in [0, {NUM_PROCESSES_ENV}={num})")
        address = env[COORDINATOR_ENV].strip()
        if ":" not in address:
            raise DistributedConfigError(f"{COORDINATOR_ENV} must be HOST:PORT, got {address!r}")
        return None if num == 1 else dict(coordinator_address=address, num_processes=num, process_id=pid)
    if env.get("JAX_COORDINATOR_ADDRESS") or env.get("SLURM_JOB_ID") and int(env.get("SLURM_NTASKS", "1")) > 1:
        return {}
    return None


def initialize_distributed(environ=None, timeout_s: int = 300) -> bool:
    """Join a multi-process run when the environment says so (`distributed_options`); returns whether
    it did. Must run before anything touches a jax backend. On CPU the cross-process collectives are
    gloo's (jax's default, set here explicitly)."""
    options = distributed_options(environ)
    if options is None:
        return False
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(**options, initialization_timeout=timeout_s)
    return True


def is_primary() -> bool:
    """Whether this process writes the run's files (process 0; always true in a single-process run)."""
    return jax.process_index() == 0


def from_primary(tree):
    """Process 0's value of `tree` (arrays, same shapes everywhere) on every process, as host numpy
    arrays; `tree` itself in a single-process run. Makes host-side state bit-identical across
    processes, which the replicated inputs of the sharded programs assume."""
    if jax.process_count() == 1:
        return tree
    from jax.experimental import multihost_utils  # noqa: PLC0415
    return multihost_utils.broadcast_one_to_all(tree)


@functools.lru_cache(maxsize=None)
def mesh(devices: tuple | None = None) -> Mesh:
    """A 1-D Mesh over `devices` (default: all of them)."""
    return Mesh(np.asarray(devices or jax.devices()), (AXIS,))


def shard_batch(tree, axis: int = 0):
    """Constrain `axis` of every leaf to be split over the mesh (leaves whose size there does not
    divide evenly are left to the partitioner). A no-op on a single device."""
    m = mesh()
    n = m.devices.size
    if n == 1:
        return tree

    def one(x):
        if x.ndim <= axis or x.shape[axis] % n:
            return x
        spec = PartitionSpec(*([None] * axis + [AXIS]))
        return jax.lax.with_sharding_constraint(x, NamedSharding(m, spec))

    return jax.tree.map(one, tree)


def spreads(batch: int, devices: int | None = None, processes: int | None = None) -> bool:
    """Whether a run with `batch` episodes per update runs on every device (inputs replicated, the
    batch sharded) rather than on the first alone: always across processes, else when there are several
    devices and the batch splits evenly over them. Replicated over devices it cannot split (the CLI's
    2 host devices and the default batch of 25), every device would compute the whole batch: measured
    on the 2-core CPU, a trained run's epoch 1.30 s replicated on 2 devices against 0.95 s on one."""
    devices = jax.device_count() if devices is None else devices
    processes = jax.process_count() if processes is None else processes
    return processes > 1 or (devices > 1 and batch % devices == 0)


def replicated() -> NamedSharding:
    """Every device of the mesh holds the whole array (what every process can read back)."""
    return NamedSharding(mesh(), PartitionSpec())
