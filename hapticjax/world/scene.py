"""MuJoCo models of the glance rig: full scenes (for rendering and C-MuJoCo checks) and one lean "slot"
model per object set, whose geoms MJX re-shapes per rollout through batched model fields.

Why slots: `geom_type` and `contype` cannot batch under vmap, but `geom_pos`, `geom_size`, `geom_quat`
(and the derived `geom_rbound`, `geom_aabb`) can. The slot model holds, per geom type, as many geoms as
the most demanding feature needs; a rollout places the features of one object there and parks the
rest far below the rig. Sockets are 20 cm apart and the pad only 8 cm wide, so a pad over the
exploration area can reach at most one socket (the one in its quadrant): the slot model instantiates
that socket only. `tests/test_world.py` checks this culling against the full object in C MuJoCo.

Mesh objects (kind "mesh") are one convex mesh asset and geom per CoACD piece (world/meshes.py), the
object centred on the area and resting on the base plate's top (z = 0). Which mesh a geom uses does not
batch, so every piece is its own slot; `single_object` gives the one-object set whose slot model holds
only that object's pieces (glance.py compiles one rollout per mesh object: docs/ycb.md measures why).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import mujoco
import numpy as np

from hapticjax.world.geom import GeomSpec
from hapticjax.world.ham import add_ham_assets, ham_geoms
from hapticjax.world.meshes import add_mesh_assets, mesh_geoms
from hapticjax.world.mesh_sets import mesh_objects
from hapticjax.world.objects import FEATURE_NAMES, SOCKETS, ObjectSet
from hapticjax.world.params import SimParams

ASSETS = Path(__file__).resolve().parent.parent.parent / "assets"
if not (ASSETS / "sensor.xml").exists():  # installed (non-editable) layout: assets shipped in the package
    ASSETS = Path(__file__).resolve().parent.parent / "assets"

PARK_Z = -1.0          # parked slot geoms sit 1 m below the base plate
PRIMITIVE_TYPES = tuple(int(t) for t in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE,
                                          mujoco.mjtGeom.mjGEOM_CAPSULE))
TYPE_NAMES = {int(mujoco.mjtGeom.mjGEOM_BOX): "box", int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
              int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule", int(mujoco.mjtGeom.mjGEOM_MESH): "mesh"}


def asset_text(name: str) -> str:
    return (ASSETS / name).read_text()


@functools.lru_cache(maxsize=None)
def feature_geoms() -> tuple[tuple[GeomSpec, ...], ...]:
    """The geoms of each of the 6 features, read from assets/features.xml (order = FEATURE_NAMES)."""
    spec = mujoco.MjSpec.from_file(str(ASSETS / "features.xml"))
    model = spec.compile()
    out = []
    for name in FEATURE_NAMES:
        body = model.body(name)
        geoms = []
        for g in range(model.ngeom):
            if model.geom_bodyid[g] != body.id:
                continue
            if model.geom_type[g] not in PRIMITIVE_TYPES:
                raise ValueError(f"features.xml: feature {name!r} uses a geom type MJX cannot collide with a box pad")
            geoms.append(GeomSpec(int(model.geom_type[g]), tuple(map(float, model.geom_size[g])),
                                  tuple(map(float, model.geom_pos[g] + model.body_pos[body.id])),
                                  tuple(map(float, model.geom_quat[g]))))
        out.append(tuple(geoms))
    return tuple(out)


def _add_geom(body, g: GeomSpec, name: str, offset=(0.0, 0.0)):
    kw = dict(name=name, type=mujoco.mjtGeom(g.type), size=list(g.size),
              pos=[g.pos[0] + offset[0], g.pos[1] + offset[1], g.pos[2]], quat=list(g.quat))
    if g.mesh:
        kw["meshname"] = g.mesh
    return body.add_geom(**kw)


def _rig_spec(params: SimParams, kind: str) -> mujoco.MjSpec:
    """assets/sensor.xml with the simulation constants of `params` applied.

    The compliant layer bears contact force through the pad's contact margin. MJX implements no margin
    for box-mesh pairs, so for the HAM set (mesh objects) the layer senses without bearing force: the
    glance ends on pressure before the object reaches the rigid backing (docs/world.md)."""
    spec = mujoco.MjSpec.from_string(asset_text("sensor.xml"))
    spec.option.timestep = params.timestep
    pad = spec.geom("pad")
    pad.size = [params.half_width, params.half_width, params.pad_half_thickness]
    pad.margin = params.skin if kind == "composite" else 0.0
    return spec


def rig_model(params: SimParams, kind: str) -> mujoco.MjModel:
    """The bare rig (pad, weld, target, base plate; no object): glance.free_descent simulates on it."""
    return _rig_spec(params, kind).compile()


def _style(geom):
    """Object geoms: collide with the pad only (contype 2 / conaffinity 1 against the pad's 1 / 2)."""
    geom.material = "feature"
    geom.contype, geom.conaffinity, geom.condim = 2, 1, 3
    geom.friction = [0.6, 0.005, 0.0001]


def add_tactile_skin(spec: mujoco.MjSpec, taxels: int, pitch: float, skin_z: float):
    """MuJoCo's native C `tactile` sensor on a non-colliding 16x16 plate mesh at the skin surface:
    the reference our JAX taxel model is validated against (MJX reads it as 0)."""
    half = taxels * pitch / 2.0
    # The builtin plate spans [-s, s]^2 with vertices at cell centres, lying at z = -scale_z in its frame.
    mesh = spec.add_mesh(name="taxels", scale=[half, half, -skin_z])
    mesh.make_plate([taxels, taxels])
    pad = spec.body("pad")
    pad.add_geom(name="skin", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="taxels", contype=0, conaffinity=0,
                 group=3, mass=0, material="skin")
    spec.add_sensor(name="tactile", type=mujoco.mjtSensor.mjSENS_TACTILE, objtype=mujoco.mjtObj.mjOBJ_MESH,
                    objname="taxels", reftype=mujoco.mjtObj.mjOBJ_GEOM, refname="skin")


def object_scene_spec(objects: ObjectSet, k: int, params: SimParams = SimParams()) -> mujoco.MjSpec:
    """The full scene of object k: every feature in its socket (composite) or the primitive (HAM)."""
    spec = _rig_spec(params, objects.kind)
    wb = spec.worldbody
    if objects.kind == "composite":
        for s, f in enumerate(objects.features[k]):
            for j, g in enumerate(feature_geoms()[f]):
                geom = _add_geom(wb, g, f"s{s}_{FEATURE_NAMES[f]}_{j}", SOCKETS[s])
                _style(geom)
    elif objects.kind == "mesh":
        obj = mesh_objects(objects)[k]
        add_mesh_assets(spec, obj, f"o{k}")
        for j, g in enumerate(mesh_geoms(obj, f"o{k}")):
            _style(_add_geom(wb, g, f"o{k}_piece{j}"))
    else:
        add_ham_assets(spec)
        for j, g in enumerate(ham_geoms()[k]):
            geom = _add_geom(wb, g, f"{objects.object_names[k]}_{j}")
            _style(geom)
    return spec


def add_whole_mesh(spec: mujoco.MjSpec, obj, name: str, collide: bool = True):
    """Object `obj` (a meshes.MeshObject) as its original, non-decomposed mesh: one mesh geom of every
    triangle. MuJoCo collides a mesh geom as its convex hull, while `mj_ray` (our taxel probe) meets its
    triangles. `collide=False` makes it a visual-only geom (renders). Shell inertia: several YCB meshes
    are not watertight, and the geom is static anyway."""
    mesh = spec.add_mesh(name=name, uservert=obj.vertices.ravel().tolist(), userface=obj.faces.ravel().tolist())
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    geom = spec.worldbody.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name)
    _style(geom)
    if not collide:
        geom.contype = geom.conaffinity = 0
    return geom


def whole_mesh_scene_spec(objects: ObjectSet, k: int, params: SimParams = SimParams()) -> mujoco.MjSpec:
    """Mesh object k as one geom of its original mesh (`add_whole_mesh`): what the authors simulated
    (their YCB objects are single mesh geoms, so convex hulls), the reference the pieces are held against
    (world/reference.py, docs/world.md "What the convex pieces change")."""
    if objects.kind != "mesh":
        raise ValueError(f"object set {objects.name!r} has no meshes")
    spec = _rig_spec(params, objects.kind)
    add_whole_mesh(spec, mesh_objects(objects)[k], f"o{k}_whole")
    return spec


# colours of the convex pieces in renders (tab10)
PIECE_RGBA = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
              (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))


def view_scene_spec(objects: ObjectSet, k: int, params: SimParams = SimParams(), pieces: bool = False) -> mujoco.MjSpec:
    """The scene pictures draw: `object_scene_spec`, except that a mesh object shows its original mesh
    (visual only) or, with `pieces`, its convex pieces (what the physics collides), each in its own colour."""
    if objects.kind != "mesh":
        return object_scene_spec(objects, k, params)
    if pieces:
        spec = object_scene_spec(objects, k, params)
        for j in range(len(mesh_objects(objects)[k].pieces)):
            spec.add_material(name=f"piece{j}", rgba=[*PIECE_RGBA[j % len(PIECE_RGBA)], 1.0])
            spec.geom(f"o{k}_piece{j}").material = f"piece{j}"
        return spec
    spec = _rig_spec(params, objects.kind)
    add_whole_mesh(spec, mesh_objects(objects)[k], f"o{k}_whole", collide=False)
    return spec


def single_object(objects: ObjectSet, k: int) -> ObjectSet:
    """The mesh set of object k alone (same glance heights): the set one per-object rollout simulates."""
    return dataclasses.replace(objects, name=f"{objects.name}-{k}", object_names=(objects.object_names[k],),
                               meshes=(objects.meshes[k],))


@dataclasses.dataclass(frozen=True)
class SlotModel:
    """The lean MJX model of an object set plus, per object and socket, the slot geometry to batch in.

    slot_pos/size/quat: [K, S, n_slots, 3|3|4] for S sockets (composite: 4; HAM: 1 at the origin);
    unused slots parked at PARK_Z with a tiny size.
    """

    model: mujoco.MjModel
    slot_ids: np.ndarray          # [n_slots] geom ids in `model`
    slot_pos: np.ndarray
    slot_size: np.ndarray
    slot_quat: np.ndarray
    pad_body: int
    pad_geom: int
    xml: str


def _slot_layout(objects: ObjectSet):
    """Per-object, per-socket list of GeomSpecs, and the slot types needed (max count per type)."""
    if objects.kind == "composite":
        per = [[feature_geoms()[f] for f in feats] for feats in objects.features]
        centres = SOCKETS
    elif objects.kind == "mesh":
        per = [[mesh_geoms(obj, f"o{k}")] for k, obj in enumerate(mesh_objects(objects))]
        centres = ((0.0, 0.0),)
    else:
        per = [[g] for g in ham_geoms()]
        centres = ((0.0, 0.0),)
    need: dict[tuple[int, str], int] = {}
    for obj in per:
        for geoms in obj:
            count: dict[tuple[int, str], int] = {}
            for g in geoms:
                count[(g.type, g.mesh)] = count.get((g.type, g.mesh), 0) + 1
            for key, n in count.items():
                need[key] = max(need.get(key, 0), n)
    return per, centres, sorted(need.items())


def slot_model(objects: ObjectSet, params: SimParams = SimParams()) -> SlotModel:
    per, centres, need = _slot_layout(objects)
    spec = _rig_spec(params, objects.kind)
    if objects.kind == "ham":
        add_ham_assets(spec)
    elif objects.kind == "mesh":
        for k, obj in enumerate(mesh_objects(objects)):
            add_mesh_assets(spec, obj, f"o{k}")
    slots: list[tuple[int, str]] = []
    for (gtype, mesh), n in need:
        for i in range(n):
            g = GeomSpec(gtype, (0.001, 0.001, 0.001), (0.0, 0.0, PARK_Z), (1.0, 0.0, 0.0, 0.0), mesh)
            geom = _add_geom(spec.worldbody, g, f"slot_{TYPE_NAMES[gtype]}{mesh}_{i}")
            _style(geom)
            slots.append((gtype, mesh))
    model = spec.compile()
    ids = np.array([model.geom(f"slot_{TYPE_NAMES[t]}{m}_{i}").id for (t, m), n in need for i in range(n)])
    K, S, n_slots = len(per), len(centres), len(slots)
    pos = np.zeros((K, S, n_slots, 3)); pos[..., 2] = PARK_Z
    size = np.full((K, S, n_slots, 3), 0.001)
    quat = np.zeros((K, S, n_slots, 4)); quat[..., 0] = 1.0
    for k, obj in enumerate(per):
        for s, geoms in enumerate(obj):
            used = [False] * n_slots
            for g in geoms:
                i = next(i for i, key in enumerate(slots) if key == (g.type, g.mesh) and not used[i])
                used[i] = True
                cx, cy = centres[s]
                pos[k, s, i] = (g.pos[0] + cx, g.pos[1] + cy, g.pos[2])
                size[k, s, i] = g.size
                quat[k, s, i] = g.quat
            for i, (t, _) in enumerate(slots):
                if t == int(mujoco.mjtGeom.mjGEOM_MESH) and used[i]:
                    # the compiler moved a mesh geom into the mesh's inertial frame: keep that offset
                    # and rotation (slots are added with identity orientation) and the compiled size
                    pos[k, s, i] += model.geom_pos[ids[i]] - (0.0, 0.0, PARK_Z)
                    quat[k, s, i] = model.geom_quat[ids[i]]
                    size[k, s, i] = model.geom_size[ids[i]]
    return SlotModel(model, ids, pos, size, quat, model.body("pad").id, model.geom("pad").id, spec.to_xml())
