"""The hapticjax cache directory, its atomic file writes and its checked entries, shared by every stage that caches (glance
tables, mesh decompositions, compiled programs). Standard library and numpy only: the CLI imports it
before MuJoCo may be loaded (render sets MUJOCO_GL first), and the world stage may not import table.py."""

from __future__ import annotations

import hashlib
import json
import os
import sys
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


def checksum(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 over the arrays' names, dtypes, shapes and bytes."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode()); h.update(str(a.dtype).encode()); h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_entry(path: Path, arrays: dict[str, np.ndarray], key: str, **meta) -> None:
    """A cache entry: the arrays plus a JSON "meta" holding `key`, their checksum and `meta`."""
    info = json.dumps({"key": key, "checksum": checksum(arrays), **meta})
    write_npz_atomic(path, {**arrays, "meta": np.array(info)})


def read_entry(path: Path, key: str, what: str, redo: str) -> dict[str, np.ndarray] | None:
    """The arrays of an entry written by write_entry for this key; None if there is none, or (with a
    note on stderr: "cached <what> ... ; <redo>") if it is for another key, corrupt or unreadable."""
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
        meta = json.loads(str(arrays.pop("meta")))
        if meta.get("key") != key or meta.get("checksum") != checksum(arrays):
            raise ValueError("key or checksum mismatch")
        return arrays
    except Exception as e:  # noqa: BLE001 - an unreadable entry is redone, never used
        print(f"hapticjax: cached {what} {path} is stale or corrupt ({e}); {redo}", file=sys.stderr)
        return None
