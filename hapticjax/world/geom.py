"""GeomSpec: one primitive geom of a feature or object, the unit scene.py places into slots."""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class GeomSpec:
    type: int                                  # mujoco.mjtGeom value
    size: tuple[float, float, float]
    pos: tuple[float, float, float]            # in the socket's (or object's) frame
    quat: tuple[float, float, float, float]    # (w, x, y, z)
    mesh: str = ""                             # mesh asset name, for mesh geoms
