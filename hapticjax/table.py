"""The glance table: every object x every grid cell, pre-recorded with MJX (paper Sec. IV-E).

`GlanceTable` is a pytree of device arrays; `lookup` maps a continuous action to the nearest cell and
jits/vmaps. `load_or_build_table` builds the table with `world.glance.run_glances` or loads it from a
content-addressed cache: the file name is a hash of everything that changes the content (MJCF text,
object set, grid, simulation parameters, package versions), the file is written atomically and
verified on load (key and array checksums); a stale or corrupt file is rebuilt, never used.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from importlib import metadata
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from hapticjax.cache import cache_root, read_entry, write_entry, write_npz_atomic
from hapticjax.config import GRID_LIMIT
from hapticjax.world.glance import glance_grid, programs, run_glances
from hapticjax.world.objects import ObjectSet, load_object_set
from hapticjax.world.params import SimParams
from hapticjax.world.scene import asset_text, slot_model

FORMAT = 1
MIN_GRID = 2


class TableError(ValueError):
    """Bad table input (grid, cache directory, file); the message says what was wrong."""


@flax.struct.dataclass
class GlanceTable:
    pressure: jax.Array   # [K, G, G, T, T] float32 in [0, 1]
    pose: jax.Array       # [K, G, G, 7] final pad pose: position (m), unit quaternion (w, x, y, z)
    lo: jax.Array         # [2] physical value of grid index 0 per action dim
    hi: jax.Array         # [2] physical value of grid index G - 1
    object_names: tuple = flax.struct.field(pytree_node=False, default=())
    param_names: tuple = flax.struct.field(pytree_node=False, default=())
    features: tuple = flax.struct.field(pytree_node=False, default=())

    @property
    def num_objects(self) -> int:
        return self.pressure.shape[0]

    @property
    def grid(self) -> int:
        return self.pressure.shape[1]

    @property
    def action_dim(self) -> int:
        return 2


def grid_index(table: GlanceTable, action: jax.Array) -> jax.Array:
    """Nearest grid cell of an action in [-1, 1]^2 (clipped first): i = floor((a + 1) / 2 * (G - 1) + 1/2).

    -1 maps to 0, +1 to G - 1, 0 to the centre cell (G odd) or to G / 2 (G even: exact ties go up).
    """
    g = table.grid
    a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    return jnp.clip(jnp.floor((a + 1.0) * 0.5 * (g - 1) + 0.5), 0, g - 1).astype(jnp.int32)


def lookup(table: GlanceTable, object_index, action) -> tuple[jax.Array, jax.Array]:
    """(pressure [T, T], pose [7]) of object `object_index` at the grid cell nearest to `action`."""
    i, j = grid_index(table, action)
    return table.pressure[object_index, i, j], table.pose[object_index, i, j]


def action_of_index(table: GlanceTable, index) -> jax.Array:
    """The action in [-1, 1]^2 at the centre of grid cell `index` (inverse of grid_index)."""
    return jnp.asarray(index, jnp.float32) / (table.grid - 1) * 2.0 - 1.0


# ----------------------------------------------------------------------------------------- cache


cache_dir = cache_root   # the table cache's directory (hapticjax/cache.py)


TABLE_PACKAGES = ("mujoco", "mujoco-mjx", "jax", "jaxlib", "hapticjax")


def package_versions(packages=TABLE_PACKAGES) -> dict:
    """{package: installed version or None}: part of the cache keys (table here, pre-training in run.py)."""
    out = {}
    for pkg in packages:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def model_text(objects: ObjectSet, params: SimParams):
    """The MJCF the build simulates: the slot model (composite, HAM), or the list of a mesh set's
    per-program models (glance.programs; they hold every piece's vertices)."""
    if objects.kind != "mesh":
        return slot_model(objects, params).xml
    return [slot_model(sub, params).xml for sub, _ in programs(objects)]


def cache_key(objects: ObjectSet, grid: int, params: SimParams) -> str:
    """Hash of everything that changes the table's content."""
    desc = {
        "format": FORMAT,
        "objects": objects.to_json(),
        "grid": grid,
        "params": params.to_json(),
        "assets": {name: asset_text(name) for name in ("sensor.xml", "features.xml")},
        "model": model_text(objects, params),
        "versions": package_versions(),
        "x64": bool(jax.config.jax_enable_x64),
    }
    return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()[:20]


def cache_path(objects: ObjectSet, grid: int, key: str, directory: Path) -> Path:
    return Path(directory) / f"table-{objects.name}-g{grid}-{key}.npz"


def _arrays_of(raw: dict, objects: ObjectSet, grid: int, params: SimParams) -> dict[str, np.ndarray]:
    g = glance_grid(objects, grid, params)
    ax0, ax1 = g.axes()
    return {
        "pressure": raw["pressure"].astype(np.float32),
        "pose": raw["pose"].astype(np.float32),
        "reason": raw["reason"].astype(np.int8),
        "steps": raw["steps"].astype(np.int16),
        f"axis_{g.names[0]}": ax0.astype(np.float32),
        f"axis_{g.names[1]}": ax1.astype(np.float32),
        "object_names": np.array(objects.object_names),
        "features": np.array(objects.features if objects.features else np.zeros((0, 4)), dtype=np.int64),
    }


def check_cache_dir(directory: Path) -> None:
    try:
        directory.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=directory, prefix=".probe", delete=True)
        probe.close()
    except OSError as e:
        raise TableError(f"cache directory {directory} is not writable ({e.strerror}); "
                         "set HAPTICJAX_CACHE to a writable directory") from None


def build_arrays(objects: ObjectSet, grid: int, params: SimParams = SimParams(), *, progress: bool = True,
                 chunk: int | None = None) -> dict[str, np.ndarray]:
    """Run every glance with MJX (no cache)."""
    if chunk is None:
        chunk = 1024 if jax.default_backend() == "cpu" else 16384
    total = objects.num_objects * grid * grid
    bar = None
    if progress:
        from tqdm import tqdm  # noqa: PLC0415
        bar = tqdm(total=total, desc=f"glance table {objects.name} {grid}x{grid}", unit="glance", file=sys.stderr)
    try:
        raw = run_glances(objects, grid, params, chunk=chunk, progress=bar.update if bar else None)
    finally:
        if bar:
            bar.close()
    return _arrays_of(raw, objects, grid, params)


def validate_grid(grid) -> int:
    if isinstance(grid, bool) or not isinstance(grid, int) or not MIN_GRID <= grid <= GRID_LIMIT:
        raise TableError(f"grid must be an integer in {MIN_GRID}..{GRID_LIMIT} (config.EnvConfig says why), "
                         f"got {grid!r}")
    return grid


def load_or_build_arrays(objects: ObjectSet, grid: int, params: SimParams = SimParams(), *,
                         progress: bool = True, directory: Path | None = None,
                         rebuild: bool = False) -> tuple[dict[str, np.ndarray], Path, bool]:
    """(arrays, cache file, built?) — from the cache when intact, else built and cached."""
    validate_grid(grid)
    directory = Path(directory) if directory is not None else cache_dir()
    check_cache_dir(directory)
    key = cache_key(objects, grid, params)
    path = cache_path(objects, grid, key, directory)
    arrays = None if rebuild else read_entry(path, key, "table", "rebuilding")
    if arrays is not None:
        return arrays, path, False
    arrays = build_arrays(objects, grid, params, progress=progress)
    write_entry(path, arrays, key, grid=grid, objects=objects.name, params=params.to_json(),
                versions=package_versions())
    return arrays, path, True


def table_from_arrays(arrays: dict[str, np.ndarray], objects: ObjectSet, grid: int,
                      params: SimParams = SimParams()) -> GlanceTable:
    g = glance_grid(objects, grid, params)
    return GlanceTable(pressure=jnp.asarray(arrays["pressure"]), pose=jnp.asarray(arrays["pose"]),
                       lo=jnp.asarray(g.lo, jnp.float32), hi=jnp.asarray(g.hi, jnp.float32),
                       object_names=tuple(objects.object_names), param_names=tuple(g.names),
                       features=tuple(tuple(f) for f in objects.features))


def load_or_build_table(objects: str | ObjectSet = "composite", grid: int = 61, *, progress: bool = True,
                        params: SimParams = SimParams(), directory: Path | None = None) -> GlanceTable:
    """The device-resident GlanceTable of an object set ('composite', 'ham' or PATH.json)."""
    objects = load_object_set(objects) if isinstance(objects, str) else objects
    arrays, _, _ = load_or_build_arrays(objects, grid, params, progress=progress, directory=directory)
    return table_from_arrays(arrays, objects, grid, params)


def export_npz(arrays: dict[str, np.ndarray], path: Path) -> None:
    """The table's arrays for use outside JAX (pressure, pose, grid axes, object names and features)."""
    write_npz_atomic(Path(path), arrays)
