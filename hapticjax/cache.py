"""The hapticjax cache directory and its atomic file writes, shared by every stage that caches (glance
tables, mesh decompositions, compiled programs). Standard library and numpy only: the CLI imports it
before MuJoCo may be loaded (render sets MUJOCO_GL first), and the world stage may not import table.py."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def cache_root() -> Path:
    """$HAPTICJAX_CACHE, else ~/.cache/hapticjax."""
    return Path(os.environ.get("HAPTICJAX_CACHE", Path.home() / ".cache" / "hapticjax"))


def write_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write to a temporary file in the same directory, then rename: readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
