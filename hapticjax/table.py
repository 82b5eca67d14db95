"""The glance table: every object x every grid cell, pre-recorded with MJX (paper Sec. IV-E).

`GlanceTable` is a pytree of device arrays; `lookup` maps a continuous action to the nearest cell and
jits/vmaps. `load_or_build_table` builds the table with `world.glance.run_glances` (MJX) or, for a
mesh set on a CPU, `world.c_glance.run_glances` (C MuJoCo; `table_backend`), or loads it from a
content-addressed cache: the file name is a hash of everything that changes the content (MJCF text,
object set, grid, simulation parameters, package versions), the file is written atomically and
verified on load (key and array checksums); a stale or corrupt file is rebuilt, never used.
"""

from __future__ import annotations

import hashlib
import json
import os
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
from hapticjax.world import c_glance
from hapticjax.world.glance import glance_grid, grid_cells, programs, run_glances
from hapticjax.world.objects import ObjectSet, load_object_set
from hapticjax.world.params import SimParams
from hapticjax.world.scene import asset_text, slot_model

FORMAT = 1
MIN_GRID = 2
DEFAULT_GRID = 61        # the paper's 61 x 61 cells (5 mm) over the composite set's 30 x 30 cm
MESH_DEFAULT_GRID = 31   # a mesh set: 31 x 31 (1 cm, the authors' ycb_rot pitch) x 9 yaw cells, ~8,600 per object


def default_grid(objects: ObjectSet) -> int:
    """The grid a command uses when none is given: 61 (the paper's), 31 for a mesh set (with its 9 phi
    cells, `glance.default_phi_cells`; 61 would be 18 phi cells, 67,000 glances per object)."""
    return MESH_DEFAULT_GRID if objects.kind == "mesh" else DEFAULT_GRID


class TableError(ValueError):
    """Bad table input (grid, cache directory, file); the message says what was wrong."""


@flax.struct.dataclass
class GlanceTable:
    """`cells` = (G_0, ..., G_{d-1}): the cells per glance parameter (d = 2: x, y or HAM's x, phi; 3:
    a mesh set's x, y, phi). A periodic axis (phi of a mesh set) wraps: its cells start at `lo` and
    stop one cell short of `hi` = lo + period. `footprint[k, i]` = (first, last) cell along axis i
    where object k presses the pad at all (any cell of the other axes): the random object offset
    (env.py) shifts the table index only so far that this range stays on the grid."""

    pressure: jax.Array   # [K, *cells, T, T] float32 in [0, 1]
    pose: jax.Array       # [K, *cells, 7] final pad pose: position (m), unit quaternion (w, x, y, z)
    lo: jax.Array         # [d] physical value of grid index 0 per action dim
    hi: jax.Array         # [d] physical value of grid index G - 1 (a periodic axis: lo + period)
    object_names: tuple = flax.struct.field(pytree_node=False, default=())
    param_names: tuple = flax.struct.field(pytree_node=False, default=())
    features: tuple = flax.struct.field(pytree_node=False, default=())
    periodic: tuple = flax.struct.field(pytree_node=False, default=())
    footprint: jax.Array | None = None   # [K, d, 2] int32 (None: `footprint_of` computes it)

    @property
    def num_objects(self) -> int:
        return self.pressure.shape[0]

    @property
    def cells(self) -> tuple[int, ...]:
        return tuple(self.pressure.shape[1:-2])

    @property
    def grid(self) -> int:
        """Cells on the first axis (on every axis of a square 2-parameter table)."""
        return self.pressure.shape[1]

    @property
    def action_dim(self) -> int:
        return len(self.cells)

    def is_periodic(self, i: int) -> bool:
        return bool(self.periodic) and bool(self.periodic[i])


def footprint_of(pressure) -> jax.Array:
    """[K, d, 2] int32 (first, last) cell per axis with any pressure (GlanceTable.footprint); an object
    that never touches the pad gets the whole axis. Plain jnp, so it also runs on a traced table."""
    pressure = jnp.asarray(pressure)
    cells = pressure.shape[1:-2]
    touched = pressure.reshape(pressure.shape[:-2] + (-1,)).max(-1) > 0      # [K, *cells]
    out = []
    for i, n in enumerate(cells):
        hit = touched.any(axis=tuple(a for a in range(1, len(cells) + 1) if a != i + 1))   # [K, n]
        some = hit.any(-1)
        first = jnp.where(some, jnp.argmax(hit, -1), 0)
        last = jnp.where(some, n - 1 - jnp.argmax(hit[:, ::-1], -1), n - 1)
        out.append(jnp.stack([first, last], -1))
    return jnp.stack(out, 1).astype(jnp.int32)


def grid_index(table: GlanceTable, action: jax.Array) -> jax.Array:
    """Nearest grid cell of an action in [-1, 1]^d (clipped first): i = floor((a + 1) / 2 * (G - 1) + 1/2).

    -1 maps to 0, +1 to G - 1, 0 to the centre cell (G odd) or to G / 2 (G even: exact ties go up).
    A periodic axis: i = floor((a + 1) / 2 * G + 1/2) mod G (so +1 and -1 are the same cell, 0).
    """
    a = jnp.clip(jnp.asarray(action, jnp.float32), -1.0, 1.0)
    cells = table.cells
    if len(set(cells)) == 1 and not any(table.is_periodic(i) for i in range(len(cells))):
        g = table.grid    # the square grid of the composite and HAM tables, as it always was
        return jnp.clip(jnp.floor((a + 1.0) * 0.5 * (g - 1) + 0.5), 0, g - 1).astype(jnp.int32)
    out = []
    for i, g in enumerate(cells):
        if table.is_periodic(i):
            out.append(jnp.mod(jnp.floor((a[..., i] + 1.0) * 0.5 * g + 0.5), g).astype(jnp.int32))
        else:
            out.append(jnp.clip(jnp.floor((a[..., i] + 1.0) * 0.5 * (g - 1) + 0.5), 0, g - 1).astype(jnp.int32))
    return jnp.stack(out, -1)


def lookup_index(table: GlanceTable, object_index, index) -> tuple[jax.Array, jax.Array]:
    """(pressure [T, T], pose [7]) of object `object_index` at grid cell `index` [d]."""
    idx = (object_index,) + tuple(index[i] for i in range(table.action_dim))
    return table.pressure[idx], table.pose[idx]


def lookup(table: GlanceTable, object_index, action) -> tuple[jax.Array, jax.Array]:
    """(pressure [T, T], pose [7]) of object `object_index` at the grid cell nearest to `action`."""
    return lookup_index(table, object_index, grid_index(table, action))


def action_of_index(table: GlanceTable, index) -> jax.Array:
    """The action in [-1, 1]^d at the centre of grid cell `index` (inverse of grid_index)."""
    index = jnp.asarray(index, jnp.float32)
    cells = table.cells
    if len(set(cells)) == 1 and not any(table.is_periodic(i) for i in range(len(cells))):
        return index / (table.grid - 1) * 2.0 - 1.0
    steps = jnp.asarray([g if table.is_periodic(i) else g - 1 for i, g in enumerate(cells)], jnp.float32)
    return index / steps * 2.0 - 1.0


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


def _key_grid(cells: tuple[int, ...]):
    """The grid as the cache key holds it: the int G of a square 2-parameter grid (as every key before
    the third axis held it, so those tables keep their keys), else the list of cells per axis."""
    return cells[0] if len(cells) == 2 and cells[0] == cells[1] else list(cells)


def grid_name(objects: ObjectSet, grid, params: SimParams = SimParams()) -> str:
    """'61' for a square 2-parameter grid, '31x31x9' otherwise (file names, progress bars)."""
    key = _key_grid(grid_cells(objects, grid, params))
    return str(key) if isinstance(key, int) else "x".join(map(str, key))


BACKENDS = ("mjx", "c")
BACKEND_ENV = "HAPTICJAX_TABLE_BACKEND"


def table_backend(objects: ObjectSet, backend: str | None = None) -> str:
    """The engine a table build runs: `backend` ('mjx' or 'c') when given; else, for a mesh set,
    $HAPTICJAX_TABLE_BACKEND when set, else 'c' (C MuJoCo, world/c_glance.py, one worker per core) on
    any machine: on 2 CPU cores MJX runs ~18 mesh glances/s, C MuJoCo ~300 (docs/ycb.md "The CPU
    build"), and on one H100's host the default YCB table took MJX 243 s on the GPU and C 39 s on the
    host's 16 cores, with the same digest as the 2-core CPU's (docs/ycb.md "The GPU target"): CPU and
    GPU machines build bit-identical tables (their cache keys still differ by the package versions).
    Only mesh sets have a C build (the composite and HAM builds cast the rays every step): asked for by
    argument on another set it is an error, while the variable, a preference for whatever a process
    builds, leaves the other sets to MJX."""
    if backend is None and os.environ.get(BACKEND_ENV):
        value = os.environ[BACKEND_ENV]
        if value not in BACKENDS:
            raise TableError(f"${BACKEND_ENV}: the table backend must be one of {', '.join(BACKENDS)}, "
                             f"got {value!r}")
        return value if objects.kind == "mesh" else "mjx"
    if backend is None:
        return "c" if objects.kind == "mesh" else "mjx"
    if backend not in BACKENDS:
        raise TableError(f"the table backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "c" and objects.kind != "mesh":
        raise TableError(f"backend c: the C MuJoCo table build is for mesh sets; {objects.name!r} is a "
                         f"{objects.kind} set (its build is MJX's)")
    return backend


def _key_desc(objects: ObjectSet, grid, params: SimParams) -> dict:
    return {
        "format": FORMAT,
        "objects": objects.to_json(),
        "grid": _key_grid(grid_cells(objects, grid, params)),
        "params": params.to_json(),
        "assets": {name: asset_text(name) for name in ("sensor.xml", "features.xml")},
        "model": model_text(objects, params),
        "versions": package_versions(),
        "x64": bool(jax.config.jax_enable_x64),
    }


def _hash_key(desc: dict, backend: str, objects: ObjectSet, params: SimParams) -> str:
    # an MJX table's key holds no backend, as every key before the C build held none; a C table's holds
    # the scenes C MuJoCo steps (reference.reference_model's, not the MJX slot models)
    if backend == "c":
        from hapticjax.world.scene import object_scene_spec  # noqa: PLC0415

        desc = {**desc, "backend": "c",
                "c_model": [object_scene_spec(objects, k, params).to_xml() for k in range(objects.num_objects)]}
    return hashlib.sha256(json.dumps(desc, sort_keys=True).encode()).hexdigest()[:20]


def cache_key(objects: ObjectSet, grid, params: SimParams, backend: str = "mjx") -> str:
    """Hash of everything that changes the table's content, the engine that built it included."""
    return _hash_key(_key_desc(objects, grid, params), backend, objects, params)


def cache_path(objects: ObjectSet, grid, key: str, directory: Path,
               params: SimParams = SimParams(), backend: str = "mjx") -> Path:
    tag = "" if backend == "mjx" else f"-{backend}"
    return Path(directory) / f"table-{objects.name}-g{grid_name(objects, grid, params)}{tag}-{key}.npz"


def table_digest(pressure, pose) -> str:
    """SHA-256 (20 hex digits) of a table's pressure and pose as float32: what a run trained on, in its
    eval.json, comparable with `hapticjax build-table`'s output (an MJX and a C table differ)."""
    h = hashlib.sha256()
    for a in (pressure, pose):
        a = np.ascontiguousarray(np.asarray(a, np.float32))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:20]


def backend_of(path: Path) -> str:
    """The engine that built the cached table at `path` (cache_path's name: '-c-' before the key)."""
    return "c" if Path(path).name.rsplit("-", 2)[-2] == "c" else "mjx"


def _arrays_of(raw: dict, objects: ObjectSet, grid, params: SimParams) -> dict[str, np.ndarray]:
    g = glance_grid(objects, grid, params)
    return {
        "pressure": raw["pressure"].astype(np.float32),
        "pose": raw["pose"].astype(np.float32),
        "reason": raw["reason"].astype(np.int8),
        "steps": raw["steps"].astype(np.int16),
        **{f"axis_{name}": ax.astype(np.float32) for name, ax in zip(g.names, g.axes())},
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


def build_arrays(objects: ObjectSet, grid, params: SimParams = SimParams(), *, progress: bool = True,
                 chunk: int | None = None, backend: str = "mjx") -> dict[str, np.ndarray]:
    """Run every glance with MJX, or C MuJoCo (`backend` 'c', a mesh set), no cache."""
    if chunk is None:
        chunk = 1024 if jax.default_backend() == "cpu" else 16384
    cells = grid_cells(objects, grid, params)
    total = objects.num_objects * int(np.prod(cells))
    bar = None
    if progress:
        from tqdm import tqdm  # noqa: PLC0415
        bar = tqdm(total=total, desc=f"glance table {objects.name} {'x'.join(map(str, cells))}"
                   + (" (C MuJoCo)" if backend == "c" else ""), unit="glance", file=sys.stderr)
    try:
        if backend == "c":
            raw = c_glance.run_glances(objects, grid, params, progress=bar.update if bar else None)
        else:
            raw = run_glances(objects, grid, params, chunk=chunk, progress=bar.update if bar else None)
    finally:
        if bar:
            bar.close()
    return _arrays_of(raw, objects, grid, params)


def validate_grid(grid, objects: ObjectSet | None = None, params: SimParams = SimParams()):
    """An int in MIN_GRID..GRID_LIMIT, or a tuple of cells per axis (x, y in that range; a mesh set's
    phi in 1..GRID_LIMIT) that `objects` has axes for; raises TableError."""
    def bad(v, lo=MIN_GRID):
        return isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= GRID_LIMIT
    if isinstance(grid, (tuple, list)):
        if not 2 <= len(grid) <= 3 or any(bad(v, 1 if i == 2 else MIN_GRID) for i, v in enumerate(grid)):
            raise TableError(f"grid must be cells per axis, x and y in {MIN_GRID}..{GRID_LIMIT} and phi in "
                             f"1..{GRID_LIMIT} (config.EnvConfig says why), got {tuple(grid)!r}")
        if objects is not None:
            try:
                grid_cells(objects, grid, params)
            except ValueError as e:
                raise TableError(str(e)) from None
        return tuple(int(v) for v in grid)
    if bad(grid):
        raise TableError(f"grid must be an integer in {MIN_GRID}..{GRID_LIMIT} (config.EnvConfig says why), "
                         f"got {grid!r}")
    return grid


def load_or_build_arrays(objects: ObjectSet, grid, params: SimParams = SimParams(), *,
                         progress: bool = True, directory: Path | None = None,
                         rebuild: bool = False, backend: str | None = None) -> tuple[dict[str, np.ndarray], Path, bool]:
    """(arrays, cache file, built?) — from the cache when intact, else built (`table_backend`) and
    cached. With no backend asked for (`backend` None, $HAPTICJAX_TABLE_BACKEND unset) a mesh set's
    table cached by the other engine is used too (say, one built with MJX on a GPU and copied here)."""
    grid = validate_grid(grid, objects, params)
    directory = Path(directory) if directory is not None else cache_dir()
    check_cache_dir(directory)
    chosen = table_backend(objects, backend)
    either = backend is None and not os.environ.get(BACKEND_ENV) and objects.kind == "mesh"
    desc = _key_desc(objects, grid, params)
    key = _hash_key(desc, chosen, objects, params)   # a C key compiles every object's scene: once
    path = cache_path(objects, grid, key, directory, params, chosen)
    if not rebuild:
        arrays = read_entry(path, key, "table", "rebuilding")
        if arrays is not None:
            return arrays, path, False
        for b in (tuple(x for x in BACKENDS if x != chosen) if either else ()):
            other = _hash_key(desc, b, objects, params)
            other_path = cache_path(objects, grid, other, directory, params, b)
            arrays = read_entry(other_path, other, "table", "rebuilding")
            if arrays is not None:
                return arrays, other_path, False
    arrays = build_arrays(objects, grid, params, progress=progress, backend=chosen)
    write_entry(path, arrays, key, grid=_key_grid(grid_cells(objects, grid, params)), objects=objects.name, params=params.to_json(),
                versions=package_versions(), backend=chosen)
    return arrays, path, True


def table_from_arrays(arrays: dict[str, np.ndarray], objects: ObjectSet, grid,
                      params: SimParams = SimParams()) -> GlanceTable:
    g = glance_grid(objects, grid, params)
    return GlanceTable(pressure=jnp.asarray(arrays["pressure"]), pose=jnp.asarray(arrays["pose"]),
                       lo=jnp.asarray(g.lo, jnp.float32), hi=jnp.asarray(g.hi, jnp.float32),
                       object_names=tuple(objects.object_names), param_names=tuple(g.names),
                       features=tuple(tuple(f) for f in objects.features),
                       periodic=tuple(g.is_periodic(i) for i in range(len(g.cells))),
                       footprint=footprint_of(arrays["pressure"]))


def load_or_build_table(objects: str | ObjectSet = "composite", grid=61, *, progress: bool = True,
                        params: SimParams = SimParams(), directory: Path | None = None,
                        backend: str | None = None) -> GlanceTable:
    """The device-resident GlanceTable of an object set ('composite', 'ham', 'ycb' or PATH.json);
    `backend` as load_or_build_arrays reads it."""
    objects = load_object_set(objects) if isinstance(objects, str) else objects
    arrays, _, _ = load_or_build_arrays(objects, grid, params, progress=progress, directory=directory,
                                        backend=backend)
    return table_from_arrays(arrays, objects, grid, params)


def export_npz(arrays: dict[str, np.ndarray], path: Path) -> None:
    """The table's arrays for use outside JAX (pressure, pose, grid axes, object names and features)."""
    write_npz_atomic(Path(path), arrays)
