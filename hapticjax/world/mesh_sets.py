"""Mesh object sets: the default YCB set, `ycb:ID,ID,...` subsets, and a user's JSON file of meshes.

Every object is placed and fit-checked (`meshes.place_object`) when the set is loaded, so a bad entry
(missing file, not a mesh, unknown YCB id, a bad scale or angle, an object that does not fit the
exploration area) fails with one message naming it before any decomposition or table work. The set
carries, per object, what changes its geometry (`MeshEntry`: source, placement, the file's SHA-256, the
decomposition options), so the table's cache key changes with any of them.

A JSON file is a list of {"name": ..., "mesh": "file.stl" | YCB id, "scale": 1, "yaw": 0,
"euler": [0, 0, 0]} (angles in degrees, mesh paths relative to the JSON file's folder).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

from hapticjax.world import meshes
from hapticjax.world.objects import ObjectSet, ObjectSetError, read_object_list

# The glance of a mesh set is vertical, over the same +-15 cm x, y area as the composite set (SimParams'
# `extent`); the skin starts 5 mm above the set's tallest object (as the composite set's start lies 5 mm
# above its tallest feature) and stops 5 mm above the support plane (so it never bears on the support).
CLEARANCE = 0.005
FLOOR = 0.005
AREA = meshes.Area()

# The authors' resting orientations (Euler angles in degrees, MuJoCo's intrinsic x-y-z), from
# `ycb_objects_custom_rotation` in their mujoco_config.py (docs/ycb.md); objects not listed rest as shipped.
AUTHORS_EULER = {
    "002": (0, 90, 0), "003": (0, 90, 0), "004": (0, 90, 0), "005": (0, 90, 0), "006": (0, 90, -67),
    "008": (0, 0, -28), "009": (0, 0, 77), "010": (90, 90, -3), "011": (0, 0, -70), "012": (0, 0, -45),
    "014": (0, 0, -42), "015": (0, -43, 32), "016": (0, 0, -86), "017": (0, 180, 0), "018": (0, 0, 60),
    "019": (0, 87.2, 15), "021": (0, 92.5, 90),
}

# The default set (docs/ycb.md says why these): cans of three diameters, four boxes of different size,
# two fruit of nearly one size, a banana, the bowl and the mug.
YCB_DEFAULT = ("002_master_chef_can", "005_tomato_soup_can", "007_tuna_fish_can", "003_cracker_box",
               "004_sugar_box", "008_pudding_box", "009_gelatin_box", "013_apple", "017_orange",
               "011_banana", "024_bowl", "025_mug")

ENTRY_KEYS = ("name", "mesh", "scale", "yaw", "euler")


@dataclasses.dataclass(frozen=True)
class MeshEntry:
    """One mesh object of a set: everything that decides its geometry, hashable (the set is a cache
    key of compiled functions). `path` is where the file was found (not part of the table key: the
    bytes are, through `sha256`); `height` is the placed object's height (m)."""

    name: str
    source: str                    # the YCB id, or the path as written in the JSON file
    path: str
    sha256: str
    scale: float
    yaw_deg: float
    euler_deg: tuple[float, float, float]
    height: float
    options: meshes.DecompositionOptions = meshes.DecompositionOptions()

    def to_json(self) -> dict:
        return {"name": self.name, "source": self.source, "sha256": self.sha256, "scale": self.scale,
                "yaw": self.yaw_deg, "euler": list(self.euler_deg), "decomposition": self.options.to_json()}


@functools.lru_cache(maxsize=256)
def _placed(name: str, source: str, base: str | None, scale, yaw_deg, euler_deg, stamp) -> meshes.PlacedMesh:
    del stamp  # part of the key only: the file's (mtime, size), so an edited file is placed again
    return meshes.place_object(name, source, scale=scale, yaw_deg=yaw_deg, euler_deg=euler_deg, base=base, area=AREA)


def _stamp(source: str, base: str | None):
    if not meshes.is_path(source):
        return None
    path = Path(source) if Path(source).is_absolute() or base is None else Path(base) / source
    try:
        st = path.stat()
    except OSError:
        return None
    return (st.st_mtime_ns, st.st_size)


def _entry(name: str, source: str, *, scale=1.0, yaw_deg=0.0, euler_deg=(0.0, 0.0, 0.0),
           base: str | None = None) -> MeshEntry:
    euler_key = tuple(euler_deg) if isinstance(euler_deg, (list, tuple)) else euler_deg
    try:
        placed = _placed(name, source, base, scale, yaw_deg, euler_key, _stamp(source, base))
    except TypeError:   # unhashable junk in the entry: let place_object name it
        placed = meshes.place_object(name, source, scale=scale, yaw_deg=yaw_deg, euler_deg=euler_deg, base=base,
                                     area=AREA)
    return MeshEntry(name, str(source), str(placed.path), placed.sha256, placed.scale, placed.yaw_deg,
                     placed.euler_deg, float(placed.vertices[:, 2].max()))


def mesh_set(name: str, entries: list[MeshEntry]) -> ObjectSet:
    """The ObjectSet of kind "mesh" over `entries` (the glance starts above the tallest of them)."""
    top = max(e.height for e in entries)
    return ObjectSet(name, "mesh", tuple(e.name for e in entries), meshes=tuple(entries),
                     glance_z=(round(top + CLEARANCE, 6), FLOOR))


def ycb_set(spec: str) -> ObjectSet:
    """`ycb` (YCB_DEFAULT) or `ycb:ID,ID,...`, each in the authors' resting orientation."""
    if spec == "ycb":
        ids, name = YCB_DEFAULT, "ycb"
    else:
        ids = tuple(i.strip() for i in spec[len("ycb:"):].split(","))
        if not ids or any(not i for i in ids):
            raise ObjectSetError(f"--objects {spec!r}: expected ycb:ID,ID,... (e.g. ycb:025_mug,011_banana)")
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ObjectSetError(f"--objects {spec!r}: YCB id {dup[0]!r} given twice")
        paths = [i for i in ids if meshes.is_path(i)]
        if paths:
            raise ObjectSetError(f"--objects {spec!r}: {paths[0]!r} is not a YCB id (files go in a JSON object set)")
        name = "ycb-" + "-".join(i.split("_")[0] for i in ids)
    entries = [_entry(i, i, euler_deg=AUTHORS_EULER.get(i.split("_")[0], (0.0, 0.0, 0.0))) for i in ids]
    return mesh_set(name, entries)


def _file_entry(path: Path, i: int, raw) -> MeshEntry:
    if not isinstance(raw, dict):
        raise ObjectSetError(f"{path}: entry {i} must be an object with a 'mesh' key, got {raw!r}")
    name = raw.get("name", f"object{i}")
    if not isinstance(name, str) or not name:
        raise ObjectSetError(f"{path}: entry {i}: 'name' must be a non-empty string, got {name!r}")
    unknown = sorted(set(raw) - set(ENTRY_KEYS))
    if unknown:
        raise ObjectSetError(f"object {name!r}: unknown key {unknown[0]!r} (use {', '.join(ENTRY_KEYS)})")
    source = raw.get("mesh")
    if not isinstance(source, str) or not source:
        raise ObjectSetError(f"object {name!r}: 'mesh' must be a file name or a YCB id, got {source!r}")
    return _entry(name, source, scale=raw.get("scale", 1.0), yaw_deg=raw.get("yaw", 0.0),
                  euler_deg=raw.get("euler", (0.0, 0.0, 0.0)), base=str(path.resolve().parent))


def mesh_set_from_file(path: str | Path) -> ObjectSet:
    """A user's JSON list of mesh objects; ObjectSetError naming the first bad entry."""
    path = Path(path)
    raw = read_object_list(path)
    names = [e.get("name", f"object{i}") if isinstance(e, dict) else None for i, e in enumerate(raw)]
    dup = sorted({n for n in names if n is not None and names.count(n) > 1})
    if dup:
        raise ObjectSetError(f"{path}: duplicate object name {dup[0]!r}")
    return mesh_set(path.stem, [_file_entry(path, i, e) for i, e in enumerate(raw)])


@functools.lru_cache(maxsize=64)
def mesh_object(entry: MeshEntry) -> meshes.MeshObject:
    """The entry's placed object with its convex pieces (CoACD, cached on disk under the mesh cache)."""
    placed = meshes.place_object(entry.name, Path(entry.path), scale=entry.scale, yaw_deg=entry.yaw_deg,
                                 euler_deg=entry.euler_deg, area=AREA)
    if placed.sha256 != entry.sha256:
        raise ObjectSetError(f"object {entry.name!r}: {entry.path} changed since the object set was loaded")
    return meshes.decompose_object(placed, entry.options)


def mesh_objects(objects: ObjectSet) -> tuple[meshes.MeshObject, ...]:
    """Every object of a mesh set, decomposed (the expensive step, after every object was checked)."""
    return tuple(mesh_object(e) for e in objects.meshes)
