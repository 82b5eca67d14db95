"""Data parallelism: the episode batch sharded over every device, parameters replicated.

Training code marks the batch axis of its rollout state with `shard_batch`; inside `jax.jit` that is a
sharding constraint on a Mesh over all devices (axis "batch"), and XLA's SPMD partitioner splits the
rollout, the losses and the backward pass across devices, with the gradient reduction (an all-reduce)
inserted where the batch is summed. Parameters carry no constraint and stay replicated. On one device
the constraint is skipped, so the single-device program is unchanged. Randomness is drawn per episode
from keys that do not depend on the device count, so results differ only by floating-point reduction
order.

Multi-host: `initialize_distributed()` calls `jax.distributed.initialize()` when the usual coordinator
environment is set (JAX_COORDINATOR_ADDRESS, or a cluster jax auto-detects such as SLURM); then
`jax.devices()` spans every host and the same Mesh covers them.
"""

from __future__ import annotations

import functools
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "batch"


def initialize_distributed() -> bool:
    """Join a multi-host run when its environment says so; returns whether it did."""
    if os.environ.get("JAX_COORDINATOR_ADDRESS") or os.environ.get("SLURM_JOB_ID") and \
            int(os.environ.get("SLURM_NTASKS", "1")) > 1:
        jax.distributed.initialize()
        return True
    return False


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
