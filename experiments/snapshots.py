"""Checkpoint snapshots: the run's own checkpoint manager keeps only its latest two, so the epochs Fig. 7
draws are copied to `run_dir/snapshots/<epoch>` as the run passes them, and read back from there (or
from the run's checkpoints) by `hapticjax.run.restore_run_state`, the one restore path.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Callable, Sequence

from experiments.script import ExperimentError

SNAPSHOTS = "snapshots"     # run_dir/snapshots/<epoch>: copies of the checkpoints Fig. 7 reads


def snapshot_epochs(requested: Sequence[int], epochs: int, checkpoint_every: int) -> list[int]:
    """The epochs whose checkpoints are kept for Fig. 7: the requested ones up to `epochs`, and the
    last. Each must be a checkpoint epoch (a multiple of checkpoint_every, or the last)."""
    chosen = sorted({e for e in requested if e <= epochs} | {epochs})
    bad = [e for e in chosen if e % checkpoint_every and e != epochs]
    if bad:
        raise ExperimentError(f"--snapshot-epochs {', '.join(map(str, bad))}: not checkpoint epochs "
                              f"(multiples of --checkpoint-every {checkpoint_every}, or the last epoch)")
    return chosen


def snapshotter(run_dir: str | Path, epochs: Sequence[int]) -> Callable[[dict], None]:
    """An `on_epoch` callback for run_training that copies the checkpoint of each epoch in `epochs` to
    run_dir/snapshots/<epoch> (the run's own manager keeps only its latest two)."""
    from hapticjax.checkpoint import checkpoint_dir

    wanted = set(epochs)
    run_dir = Path(run_dir)

    def on_epoch(line: dict) -> None:
        e = line["epoch"]
        if e in wanted:
            src, dst = checkpoint_dir(run_dir) / str(e), run_dir.absolute() / SNAPSHOTS / str(e)
            if dst.exists():
                shutil.rmtree(dst)
            shutil.copytree(src, dst)
    return on_epoch


def _roots(run_dir: str | Path) -> tuple[Path, Path]:
    """Where a run's restorable states lie: its snapshots first, then its own (latest) checkpoints."""
    from hapticjax.checkpoint import checkpoint_dir
    return Path(run_dir).absolute() / SNAPSHOTS, checkpoint_dir(run_dir)


def available_epochs(run_dir: str | Path) -> list[int]:
    """Epochs with a restorable state: snapshots and the run's own (latest) checkpoints."""
    found = set()
    for d in _roots(run_dir):
        if d.is_dir():
            found |= {int(p.name) for p in d.iterdir() if p.name.isdigit()}
    return sorted(found)


def restore_params(run_dir: str | Path, epoch: int, config, table):
    """The (seed-batched) training parameters of `epoch` of the run of `config` in `run_dir`, from a
    snapshot or the run's checkpoints, as host arrays (uncommitted, so jit may place them as its
    sharding, e.g. over host devices, wants)."""
    import jax
    import numpy as np
    from hapticjax.run import SavedRun, restore_run_state

    for root in _roots(run_dir):
        if (root / str(epoch)).is_dir():
            run = SavedRun(path=Path(run_dir).absolute(), config=config, epoch=epoch, eval=None)
            return jax.tree.map(np.asarray, restore_run_state(run, table, directory=root).train.params)
    raise ExperimentError(f"{run_dir}: no checkpoint of epoch {epoch} (have: "
                          f"{', '.join(map(str, available_epochs(run_dir))) or 'none'})")
