"""The HAM primitive set (Fleer et al.; paper Sec. IV): a cube, a triangular prism and two upright
cylinders of different radius. MJX cannot collide a box pad with cylinders, so the prism and the
cylinders are small convex meshes (a 20-gon prism for each cylinder). Each object rests on a thin post
whose top is at POST_TOP, so a pad tilted by up to 90 degrees never reaches the base plate."""

from __future__ import annotations

import mujoco
import numpy as np

from hapticjax.world.geom import GeomSpec

POST_TOP = 0.06          # objects stand on a post; their centre is at POST_TOP + half height
HALF_HEIGHT = 0.025      # prism and cylinders are 5 cm tall
CUBE_HALF = 0.02         # the cube is 4 cm: lower, and a smaller square than the large cylinder's disc
PIVOT = (0.0, 0.0, POST_TOP + HALF_HEIGHT)  # glance lines are defined around this point (docs/world.md)
CYL_SIDES = 20           # MJX warns on (and slows down with) faces of more than 20 vertices


def _prism_vertices(width=0.06, height=0.05, length=0.06):
    """Triangular cross-section in the x-z plane (apex up), extruded along y; centred at the origin."""
    tri = [(-width / 2, -height / 2), (width / 2, -height / 2), (0.0, height / 2)]
    return np.array([(x, y, z) for y in (-length / 2, length / 2) for x, z in tri])


def _cylinder_vertices(radius, height=0.05, sides=CYL_SIDES):
    a = np.arange(sides) * 2 * np.pi / sides
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], -1)
    return np.array([(x, y, z) for z in (-height / 2, height / 2) for x, y in ring])


MESHES = {
    "prism": _prism_vertices(),
    "cyl_small": _cylinder_vertices(0.015),
    "cyl_large": _cylinder_vertices(0.03),
}


def add_ham_assets(spec: mujoco.MjSpec):
    for name, vert in MESHES.items():
        spec.add_mesh(name=name, uservert=vert.ravel().tolist())
    spec.worldbody.add_geom(name="post", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.006, POST_TOP / 2, 0],
                            pos=[0, 0, POST_TOP / 2], material="feature", contype=2, conaffinity=1)


def ham_geoms() -> tuple[tuple[GeomSpec, ...], ...]:
    """One geom per object, centred above the post."""
    c = (0.0, 0.0, POST_TOP + HALF_HEIGHT)
    q = (1.0, 0.0, 0.0, 0.0)
    mesh = int(mujoco.mjtGeom.mjGEOM_MESH)
    return (
        (GeomSpec(int(mujoco.mjtGeom.mjGEOM_BOX), (CUBE_HALF,) * 3, (0.0, 0.0, POST_TOP + CUBE_HALF), q),),
        (GeomSpec(mesh, (0.0, 0.0, 0.0), c, q, "prism"),),
        (GeomSpec(mesh, (0.0, 0.0, 0.0), c, q, "cyl_small"),),
        (GeomSpec(mesh, (0.0, 0.0, 0.0), c, q, "cyl_large"),),
    )
