"""Object sets in their abstract form: composite objects as feature tuples, and the HAM primitives.

This is the representation the analytic optimum works on (paper Sec. IV-C); `scene.py` turns it into
MuJoCo geometry. A user's own composite set is a JSON list of {"name": ..., "features": [f0, f1, f2, f3]}
(or plain 4-lists), over the 6 features below.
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
    the 4 primitive shapes, `features` empty."""

    name: str
    kind: str
    object_names: tuple[str, ...]
    features: tuple[tuple[int, ...], ...] = ()

    @property
    def num_objects(self) -> int:
        return len(self.object_names)

    def to_json(self) -> dict:
        return {"name": self.name, "kind": self.kind, "object_names": list(self.object_names),
                "features": [list(f) for f in self.features]}


def composite_set() -> ObjectSet:
    return ObjectSet("composite", "composite", tuple(f"object{k}" for k in range(13)), COMPOSITE_TABLE_I)


def ham_set() -> ObjectSet:
    return ObjectSet("ham", "ham", HAM_NAMES)


def _parse_entry(i: int, entry) -> tuple[str, tuple[int, ...]]:
    if isinstance(entry, dict):
        if "features" not in entry:
            raise ObjectSetError(f"entry {i}: missing key 'features'")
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


def composite_from_file(path: str | Path) -> ObjectSet:
    """Load a user's composite set; raises ObjectSetError naming the first bad entry."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except OSError as e:
        raise ObjectSetError(f"cannot read object file {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise ObjectSetError(f"{path}: not valid JSON ({e.msg}, line {e.lineno})") from None
    if not isinstance(raw, list) or not raw:
        raise ObjectSetError(f"{path}: expected a non-empty JSON list of objects")
    parsed = [_parse_entry(i, e) for i, e in enumerate(raw)]
    names = [n for n, _ in parsed]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ObjectSetError(f"{path}: duplicate object name {sorted(dup)[0]!r}")
    return ObjectSet(path.stem, "composite", tuple(names), tuple(f for _, f in parsed))


def load_object_set(spec: str) -> ObjectSet:
    """`composite`, `ham`, or a path to a JSON file of composite objects."""
    if spec == "composite":
        return composite_set()
    if spec == "ham":
        return ham_set()
    if spec.endswith(".json") or Path(spec).exists():
        return composite_from_file(spec)
    raise ObjectSetError(f"unknown object set {spec!r}: use 'composite', 'ham' or a PATH.json")
