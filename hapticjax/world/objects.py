"""Object sets in their abstract form: composite objects as feature tuples, the HAM primitives, and
mesh objects (kind "mesh": YCB meshes or a user's files, parsed in `mesh_sets.py`).

This is the representation the analytic optimum works on (paper Sec. IV-C); `scene.py` turns it into
MuJoCo geometry. A user's own composite set is a JSON list of {"name": ..., "features": [f0, f1, f2, f3]}
(or plain 4-lists), over the 6 features below; a list of {"name": ..., "mesh": ...} entries is a mesh set.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

NUM_FEATURES = 6
NUM_SOCKETS = 4
FEATURE_NAMES = ("plate", "dome", "ridge", "cross", "bars", "bumps")
# Socket centres (x, y) in metres, index order of the paper's Fig. 4.
SOCKETS = ((-0.1, 0.1), (0.1, 0.1), (-0.1, -0.1), (0.1, -0.1))

# Table I of the paper, exactly.
COMPOSITE_TABLE_I = (
    (2, 2, 3, 0), (1, 2, 3, 5), (1, 2, 4, 4), (1, 2, 4, 5), (2, 2, 4, 4),
    (2, 2, 3, 5), (2, 3, 4, 1), (2, 3, 4, 4), (3, 3, 3, 4), (3, 2, 3, 2),
    (2, 3, 3, 5), (2, 2, 4, 5), (3, 3, 3, 2),
)

HAM_NAMES = ("cube", "prism", "cylinder_small", "cylinder_large")


class ObjectSetError(ValueError):
    """A malformed object-set description; the message names the bad entry."""


@dataclasses.dataclass(frozen=True)
class ObjectSet:
    """A named set of objects. kind "composite": `features[k]` is object k's 4-tuple; kind "ham":
    the 4 primitive shapes, `features` empty; kind "mesh": `meshes[k]` is object k's
    `mesh_sets.MeshEntry` (source, placement, file hash, decomposition options) and `glance_z` the
    skin heights (start, lower limit) of the set's vertical glance, the start above its tallest object."""

    name: str
    kind: str
    object_names: tuple[str, ...]
    features: tuple[tuple[int, ...], ...] = ()
    meshes: tuple = ()
    glance_z: tuple[float, ...] = ()

    @property
    def num_objects(self) -> int:
        return len(self.object_names)

    def to_json(self) -> dict:
        out = {"name": self.name, "kind": self.kind, "object_names": list(self.object_names),
               "features": [list(f) for f in self.features]}
        if self.kind == "mesh":   # keys for mesh sets only: the composite and HAM keys (and tables) stay
            out["meshes"] = [m.to_json() for m in self.meshes]
            out["glance_z"] = list(self.glance_z)
        return out


def composite_set() -> ObjectSet:
    return ObjectSet("composite", "composite", tuple(f"object{k}" for k in range(13)), COMPOSITE_TABLE_I)


def ham_set() -> ObjectSet:
    return ObjectSet("ham", "ham", HAM_NAMES)


def random_composite_set(k: int, seed: int, features: tuple[int, ...] | None = None) -> ObjectSet:
    """K distinct composite objects drawn uniformly (without replacement) from all feature tuples over
    `features` (default all 6; a subset such as (1, 2, 3, 4) gives sets as hard as Table I, where most
    sockets hold one of few features).

    For tuning on object sets that are not the one the results are reported on (the paper's Table I):
    a set is a pure function of (k, seed, features), so it can be named and rebuilt anywhere."""
    features = tuple(range(NUM_FEATURES)) if features is None else tuple(features)
    if (not features or len(set(features)) != len(features)
            or any(isinstance(f, bool) or not isinstance(f, int) or not 0 <= f < NUM_FEATURES for f in features)):
        raise ObjectSetError(f"--features: need distinct integers in 0..{NUM_FEATURES - 1}, got {list(features)}")
    n = len(features) ** NUM_SOCKETS
    if isinstance(k, bool) or not isinstance(k, int) or not 2 <= k <= n:
        raise ObjectSetError(f"--random: the number of objects must be an integer in 2..{n} "
                             f"({len(features)} features over {NUM_SOCKETS} sockets), got {k!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ObjectSetError(f"--seed: must be an integer >= 0, got {seed!r}")
    import numpy as np  # noqa: PLC0415

    codes = np.random.default_rng(seed).choice(n, size=k, replace=False)
    f = len(features)
    feats = tuple(tuple(features[int(c) // f ** s % f] for s in range(NUM_SOCKETS)) for c in codes)
    tag = "" if len(features) == NUM_FEATURES else "-f" + "".join(map(str, features))
    return ObjectSet(f"random{k}-s{seed}{tag}", "composite", tuple(f"object{i}" for i in range(k)), feats)


def composite_json(objects: ObjectSet) -> list[dict]:
    """The file form that `composite_from_file` reads back."""
    return [{"name": n, "features": list(f)} for n, f in zip(objects.object_names, objects.features)]


def _parse_entry(i: int, entry) -> tuple[str, tuple[int, ...]]:
    if isinstance(entry, dict):
        if "features" not in entry:
            raise ObjectSetError(f"entry {i}: missing key 'features' (a composite object) or 'mesh' (a mesh object)")
        name, feats = entry.get("name", f"object{i}"), entry["features"]
        if not isinstance(name, str) or not name:
            raise ObjectSetError(f"entry {i}: 'name' must be a non-empty string, got {name!r}")
    else:
        name, feats = f"object{i}", entry
    if not isinstance(feats, (list, tuple)) or len(feats) != NUM_SOCKETS:
        raise ObjectSetError(f"entry {i} ({name}): features must be a list of {NUM_SOCKETS}, got {feats!r}")
    for f in feats:
        if isinstance(f, bool) or not isinstance(f, int) or not 0 <= f < NUM_FEATURES:
            raise ObjectSetError(
                f"entry {i} ({name}): feature {f!r} is not an integer in 0..{NUM_FEATURES - 1}")
    return name, tuple(feats)


def read_object_list(path: Path) -> list:
    """The non-empty JSON list of an object file (composite or mesh entries); ObjectSetError saying
    what is wrong with the file itself."""
    try:
        raw = json.loads(path.read_text())
    except OSError as e:
        raise ObjectSetError(f"cannot read object file {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise ObjectSetError(f"{path}: not valid JSON ({e.msg}, line {e.lineno})") from None
    if not isinstance(raw, list) or not raw:
        raise ObjectSetError(f"{path}: expected a non-empty JSON list of objects")
    return raw


def composite_from_file(path: str | Path) -> ObjectSet:
    """Load a user's composite set; raises ObjectSetError naming the first bad entry."""
    path = Path(path)
    raw = read_object_list(path)
    parsed = [_parse_entry(i, e) for i, e in enumerate(raw)]
    names = [n for n, _ in parsed]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ObjectSetError(f"{path}: duplicate object name {sorted(dup)[0]!r}")
    return ObjectSet(path.stem, "composite", tuple(names), tuple(f for _, f in parsed))


def _is_mesh_file(path: Path) -> bool:
    """A JSON list whose first entry has a "mesh" key holds mesh objects (mesh_sets.py reads it)."""
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False   # composite_from_file names the problem
    return isinstance(raw, list) and bool(raw) and isinstance(raw[0], dict) and "mesh" in raw[0]


def load_object_set(spec: str) -> ObjectSet:
    """`composite`, `ham`, `ycb` (the default YCB set), `ycb:ID,ID,...`, or a path to a JSON file of
    composite objects or of mesh objects. A mesh set places and fit-checks every object here, before any
    decomposition or table work."""
    if spec == "composite":
        return composite_set()
    if spec == "ham":
        return ham_set()
    if spec == "ycb" or spec.startswith("ycb:"):
        from hapticjax.world import mesh_sets  # noqa: PLC0415 - needs trimesh (the ycb extra)
        return mesh_sets.ycb_set(spec)
    if spec.endswith(".json") or Path(spec).exists():
        if _is_mesh_file(Path(spec)):
            from hapticjax.world import mesh_sets  # noqa: PLC0415
            return mesh_sets.mesh_set_from_file(spec)
        return composite_from_file(spec)
    raise ObjectSetError(f"unknown object set {spec!r}: use 'composite', 'ham', 'ycb', 'ycb:ID,ID,...' or a PATH.json")
