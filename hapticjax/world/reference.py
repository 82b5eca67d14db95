"""A glance in plain C MuJoCo (mujoco.mj_step, mj_ray), on the full object scene: the independent
reference that tests hold the MJX rollout (slot model, culled sockets, float32) against."""

from __future__ import annotations

import mujoco
import numpy as np

from hapticjax.world.glance import BLOCKED, CONTACT, LIMIT, num_steps, start_pose
from hapticjax.world.objects import ObjectSet
from hapticjax.world.params import SimParams
from hapticjax.world.scene import add_tactile_skin, object_scene_spec, whole_mesh_scene_spec
from hapticjax.world.tactile import taxel_offsets


def reference_model(objects: ObjectSet, k: int, p: SimParams, with_tactile: bool = True) -> mujoco.MjModel:
    spec = object_scene_spec(objects, k, p)
    if with_tactile:
        add_tactile_skin(spec, p.taxels, p.pitch, -(p.pad_half_thickness + p.skin))
    return spec.compile()


def whole_mesh_model(objects: ObjectSet, k: int, p: SimParams) -> mujoco.MjModel:
    """Mesh object k as one geom of its original mesh (scene.whole_mesh_scene_spec): C MuJoCo collides it
    as its convex hull, and mj_ray meets its triangles. Pass it as `reference_glance(..., m=...)`."""
    return whole_mesh_scene_spec(objects, k, p).compile()


def c_pressure_image(m: mujoco.MjModel, d: mujoco.MjData, p: SimParams) -> np.ndarray:
    """Our taxel model (tactile.py) evaluated with C MuJoCo's mj_ray."""
    pad = m.body("pad").id
    rot = d.xmat[pad].reshape(3, 3)
    down = -rot[:, 2].copy()
    depth = 2.0 * p.pad_half_thickness + p.skin
    out = np.zeros(p.taxels * p.taxels)
    geomid = np.zeros(1, np.int32)
    geomgroup = np.array([1, 1, 1, 0, 1, 1], np.uint8)  # group 3 holds the non-colliding skin mesh
    for n, off in enumerate(taxel_offsets(p)):
        origin = d.xpos[pad] + rot @ off
        dist = mujoco.mj_ray(m, d, origin, down, geomgroup, 1, pad, geomid)
        if dist >= 0:
            out[n] = np.clip((depth - dist) / p.skin, 0.0, 1.0)
    return out.reshape(p.taxels, p.taxels)


def native_tactile_image(m: mujoco.MjModel, d: mujoco.MjData, p: SimParams) -> np.ndarray:
    """MuJoCo's own C `tactile` sensor (penetration depth of each plate vertex), normalised like ours
    and arranged on our taxel grid."""
    pad, skin, mesh = m.body("pad").id, m.geom("skin").id, m.mesh("taxels").id
    verts = m.mesh_vert[m.mesh_vertadr[mesh]: m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
    world = d.geom_xpos[skin] + verts @ d.geom_xmat[skin].reshape(3, 3).T
    local = (world - d.xpos[pad]) @ d.xmat[pad].reshape(3, 3)
    half = (p.taxels - 1) / 2.0
    ii = np.round(local[:, 0] / p.pitch + half).astype(int)
    jj = np.round(local[:, 1] / p.pitch + half).astype(int)
    adr = m.sensor("tactile").adr[0]
    depth = d.sensordata[adr: adr + verts.shape[0]]
    img = np.zeros((p.taxels, p.taxels))
    img[ii, jj] = np.clip(depth / p.skin, 0.0, 1.0)
    return img


def reference_glance(objects: ObjectSet, k: int, a0: float, a1: float, p: SimParams = SimParams(),
                     m: mujoco.MjModel | None = None, a2: float | None = None):
    """(pressure [T, T], pose [7], reason, steps) of one glance, stepping C MuJoCo like glance.py
    (`a2`: a mesh set's pad yaw phi)."""
    m = m or reference_model(objects, k, p, with_tactile=False)
    d = mujoco.MjData(m)
    # the same start convention as the MJX rollout: glance.start_pose itself
    pos, quat, inward, travel = (np.asarray(v, np.float64) for v in
                                 start_pose(objects, np.float32(a0), np.float32(a1), p,
                                            None if a2 is None else np.float32(a2)))
    d.qpos[:3], d.qpos[3:7], d.qvel[:3] = pos, quat, p.speed * inward
    d.mocap_pos[0], d.mocap_quat[0] = pos, quat
    mujoco.mj_forward(m, d)
    pad = m.body("pad").id
    img = np.zeros((p.taxels, p.taxels)); pose = np.concatenate([pos, quat])
    for t in range(num_steps(objects, p)):
        moved = min((t + 1) * p.speed * p.timestep, travel + p.block_lag)
        d.mocap_pos[0] = pos + moved * inward
        mujoco.mj_step(m, d)
        # after mj_step (as after mjx.step) xpos and geom_xpos hold the kinematics of the step's start
        new = c_pressure_image(m, d, p)
        xpos, xquat = d.xpos[pad].copy(), d.xquat[pad].copy()
        lag = np.linalg.norm(d.mocap_pos[0] - xpos)
        if new.sum() >= p.threshold:
            reason = CONTACT
        elif np.dot(xpos - pos, inward) >= travel:
            reason = LIMIT
        elif lag > p.block_lag:
            reason = BLOCKED
        else:
            continue
        return new, np.concatenate([xpos, xquat]), reason, t + 1
    return img, pose, 0, num_steps(objects, p)
