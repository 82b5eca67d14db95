"""Orbax checkpoints of a run's whole state, so `--resume` continues exactly where a run stopped.

A checkpoint is one pytree (parameters, optimiser state, best-so-far parameters and scores, epochs
done), saved under `<out>/checkpoints/<epochs done>`. Restoring needs a template of the same structure
(a freshly initialised state), which also restores optax's named-tuple states faithfully. Saves are
synchronous: a run killed mid-save leaves the previous checkpoint, which orbax only replaces once the
new one is complete.

In a multi-process run (parallel.initialize_distributed) only process 0 checkpoints: its manager runs
over process 0 alone (orbax's active_processes) and saves host numpy copies of the state, which is
replicated, so no other process takes part or needs to see the directory; a resume restores on process
0 and run.py hands the state to the others (parallel.from_primary).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp


def checkpoint_dir(out_dir: str | Path) -> Path:
    return Path(out_dir).absolute() / "checkpoints"


def _multiprocess() -> bool:
    return jax.process_count() > 1


def manager(out_dir: str | Path, max_to_keep: int = 2) -> ocp.CheckpointManager:
    """The run's checkpoint manager; in a multi-process run, process 0's alone (see module doc)."""
    kw = {}
    if _multiprocess():
        kw["multiprocessing_options"] = ocp.options.MultiprocessingOptions(primary_host=0, active_processes={0})
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                           enable_async_checkpointing=False, **kw)
    return ocp.CheckpointManager(checkpoint_dir(out_dir), item_handlers=ocp.StandardCheckpointHandler(),
                                 options=options)


def reader(directory: str | Path) -> ocp.CheckpointManager:
    """A read-only manager of the checkpoints in `directory` (an existing run's checkpoint_dir, or copies
    of some of them elsewhere); it creates, saves and deletes nothing, for callers that only look at a
    run (replay, the benchmark with a run's parameters, the experiments' figures)."""
    absl = logging.getLogger("absl")
    level = absl.level
    absl.setLevel(logging.ERROR)    # orbax warns that a read-only manager saves nothing
    try:
        return ocp.CheckpointManager(Path(directory).absolute(), item_handlers=ocp.StandardCheckpointHandler(),
                                     options=ocp.CheckpointManagerOptions(
                                         read_only=True, create=False, enable_async_checkpointing=False))
    finally:
        absl.setLevel(level)


def save(mngr: ocp.CheckpointManager, step: int, state: Any) -> None:
    if _multiprocess():   # orbax refuses process-local jax.Arrays there; the state is replicated
        state = jax.device_get(state)
    mngr.save(step, args=ocp.args.StandardSave(state), force=True)
    mngr.wait_until_finished()


def latest_step(mngr: ocp.CheckpointManager) -> int | None:
    return mngr.latest_step()


def _leaf_shapes(tree) -> dict[str, tuple]:
    """{"a.b.0": (shape, dtype)} of a pytree's leaves: orbax saves dataclasses and named tuples as dicts
    and lists, so paths are compared as their simple key strings, not by key type."""
    return {jax.tree_util.keystr(path, simple=True, separator="."): (tuple(leaf.shape), np.dtype(leaf.dtype).name)
            for path, leaf in jax.tree.leaves_with_path(tree)}


def check_matches(mngr: ocp.CheckpointManager, template: Any, step: int) -> None:
    """Raise ValueError naming the first leaf where checkpoint `step` differs from `template` (another
    structure, shape or dtype), read from the checkpoint's metadata before any restore starts: a restore
    that fails half-way leaves orbax's reading coroutines unawaited. Silent where the metadata can't be
    read (the restore then finds the mismatch itself)."""
    try:
        metadata = mngr.item_metadata(step)
    except (ValueError, KeyError, FileNotFoundError):
        return
    if metadata is None or not jax.tree.leaves(metadata):
        return
    saved, wanted = _leaf_shapes(metadata), _leaf_shapes(template)
    describe = lambda leaf: "no such leaf" if leaf is None else f"shape {leaf[0]} {leaf[1]}"
    for path in sorted(saved.keys() | wanted.keys()):
        if saved.get(path) != wanted.get(path):
            raise ValueError(f"{path}: the checkpoint has {describe(saved.get(path))}, "
                             f"expected {describe(wanted.get(path))}")


def restore(mngr: ocp.CheckpointManager, template: Any, step: int | None = None) -> tuple[Any, int]:
    """(state, step) of checkpoint `step` (default: the latest); raises FileNotFoundError if none.
    The arrays come back uncommitted (on the default device, free to move): orbax would commit them to
    the template's devices, and a state committed to one device clashes with the sharding constraints
    of the data-parallel step over several (parallel.shard_batch), e.g. the CLI's one device per CPU core.
    Leaves must be plain numeric arrays held by this process (what every state here is: no typed PRNG
    keys, no arrays spread over several hosts). A checkpoint of another structure raises ValueError
    before restoring (check_matches)."""
    step = mngr.latest_step() if step is None else step
    if step is None:
        raise FileNotFoundError(f"no checkpoint in {mngr.directory}")
    if _multiprocess():
        template = jax.device_get(template)
    check_matches(mngr, template, step)
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
    restored = mngr.restore(step, args=ocp.args.StandardRestore(abstract))
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), restored), step
