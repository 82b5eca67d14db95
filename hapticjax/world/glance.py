"""One haptic glance as an MJX rollout, vmapped over objects x grid cells and chunked.

A glance: the pad starts above the object, oriented by the glance parameters, with its target moving
along the pad's inward normal at constant speed; the pad follows through the soft weld. The glance ends
at the first step where (a) the summed pressure passes `threshold` (contact), (b) the pad has reached
the lower limit, or (c) the pad lags its target by more than `block_lag` (blocked). From then
on the target holds still and the recorded image and pose are frozen. A fixed-length `lax.scan` with
this masking runs every glance of a chunk in one jitted call.

Mesh sets cast the taxel rays once, at the start, and between casts move the hits with the pad along
its normal (`tactile.shifted_distances`, exact while the pad only translates along the rays, as it does
until the object bears on it); the recorded image is cast again at the recorded pose. Ray casts against
meshes test every triangle of every piece and cost ~10x the physics step per glance step on a CPU
(docs/ycb.md), so casting every step would make them the build's cost.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from hapticjax.world.mjx_import import mjx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from hapticjax.world.ham import PIVOT
from hapticjax.world.objects import ObjectSet
from hapticjax.world.params import SimParams
from hapticjax.world.scene import SlotModel, single_object, slot_model
from hapticjax.world.tactile import pressure_image, pressure_of_distances, shifted_distances, taxel_distances

CONTACT, BLOCKED, LIMIT = 1, 2, 3  # stop reasons


@dataclasses.dataclass(frozen=True)
class GlanceGrid:
    """The glance-parameter grid of an object set: axis names and physical ranges."""

    names: tuple[str, str]
    lo: tuple[float, float]
    hi: tuple[float, float]
    size: int

    def axes(self) -> list[np.ndarray]:
        return [np.linspace(self.lo[i], self.hi[i], self.size) for i in range(2)]


def glance_grid(objects: ObjectSet, grid: int, p: SimParams) -> GlanceGrid:
    if objects.kind in ("composite", "mesh"):
        return GlanceGrid(("x", "y"), (-p.extent, -p.extent), (p.extent, p.extent), grid)
    phi = math.radians(p.ham_phi_deg)
    return GlanceGrid(("x", "phi"), (-p.ham_x, -phi), (p.ham_x, phi), grid)


def start_pose(objects: ObjectSet, a0, a1, p: SimParams):
    """Pad start position, quaternion (w, x, y, z), inward unit normal and travel to the lower limit."""
    lift = p.skin + p.pad_half_thickness  # pad centre above its skin surface
    if objects.kind in ("composite", "mesh"):
        z_start, z_limit = vertical_span(objects, p)
        pos = jnp.stack([a0, a1, jnp.asarray(z_start + lift, a0.dtype)])
        quat = jnp.array([1.0, 0.0, 0.0, 0.0], a0.dtype)
        inward = jnp.array([0.0, 0.0, -1.0], a0.dtype)
        return pos, quat, inward, z_start - z_limit
    # HAM: tilt phi about y; x shifts the approach line along the tilted pad's x axis (docs/world.md)
    c, s = jnp.cos(a1), jnp.sin(a1)
    normal = jnp.stack([s, jnp.zeros_like(s), c])
    tangent = jnp.stack([c, jnp.zeros_like(c), -s])
    pos = jnp.asarray(PIVOT, a0.dtype) + a0 * tangent + (p.ham_start + lift) * normal
    quat = jnp.stack([jnp.cos(a1 / 2), jnp.zeros_like(a1), jnp.sin(a1 / 2), jnp.zeros_like(a1)])
    return pos, quat, -normal, p.ham_start - p.ham_limit


def vertical_span(objects: ObjectSet, p: SimParams) -> tuple[float, float]:
    """Skin heights (start, lower limit) of a vertical glance: SimParams' for the composite set, the
    set's own for a mesh set (start above its tallest object; kept out of SimParams so that adding them
    renamed no cached table)."""
    return tuple(objects.glance_z) if objects.kind == "mesh" else (p.z_start, p.z_limit)


def num_steps(objects: ObjectSet, p: SimParams) -> int:
    if objects.kind == "ham":
        travel = p.ham_start - p.ham_limit
    else:
        z_start, z_limit = vertical_span(objects, p)
        travel = z_start - z_limit
    return int(math.ceil((travel + p.block_lag) / (p.speed * p.timestep))) + 2


def socket_of(objects: ObjectSet, a0, a1):
    """The only socket the pad can reach at (x, y): the one in its quadrant (HAM: the single object)."""
    if objects.kind != "composite":
        return jnp.zeros_like(a0, dtype=jnp.int32)
    return jnp.where(a1 > 0, 0, 2) + jnp.where(a0 > 0, 1, 0)


def _slot_fields(sm: SlotModel, dtype):
    """Per-(object, socket) full geom_pos/size/quat/rbound/aabb arrays, [K, S, ngeom, ...]."""
    m = sm.model
    K, S = sm.slot_pos.shape[:2]
    pos = np.broadcast_to(m.geom_pos, (K, S) + m.geom_pos.shape).copy()
    size = np.broadcast_to(m.geom_size, (K, S) + m.geom_size.shape).copy()
    quat = np.broadcast_to(m.geom_quat, (K, S) + m.geom_quat.shape).copy()
    rbound = np.broadcast_to(m.geom_rbound, (K, S) + m.geom_rbound.shape).copy()
    aabb = np.broadcast_to(m.geom_aabb, (K, S) + m.geom_aabb.shape).copy()
    for i, g in enumerate(sm.slot_ids):
        t = m.geom_type[g]
        pos[:, :, g], quat[:, :, g] = sm.slot_pos[:, :, i], sm.slot_quat[:, :, i]
        if t == mujoco.mjtGeom.mjGEOM_MESH:
            continue  # a mesh keeps its compiled size and bounds
        sz = sm.slot_size[:, :, i]
        size[:, :, g] = sz
        if t == mujoco.mjtGeom.mjGEOM_SPHERE:
            half = np.repeat(sz[..., :1], 3, -1)
            rbound[:, :, g] = sz[..., 0]
        elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            half = np.stack([sz[..., 0], sz[..., 0], sz[..., 0] + sz[..., 1]], -1)
            rbound[:, :, g] = sz[..., 0] + sz[..., 1]
        else:  # box
            half = sz
            rbound[:, :, g] = np.linalg.norm(sz, axis=-1)
        aabb[:, :, g] = np.concatenate([np.zeros_like(half), half], -1)
    cast = lambda a: jnp.asarray(a, dtype)
    return dict(geom_pos=cast(pos), geom_size=cast(size), geom_quat=cast(quat),
                geom_rbound=cast(rbound), geom_aabb=cast(aabb))


def make_rollout(objects: ObjectSet, p: SimParams, sm: SlotModel | None = None) -> Callable:
    """rollout(k, a0, a1) -> (pressure [T, T], pose [7], reason, steps) for one glance; vmap it."""
    sm = sm or slot_model(objects, p)
    mx = mjx.put_model(sm.model)
    dtype = mx.geom_pos.dtype
    fields = _slot_fields(sm, dtype)
    n = num_steps(objects, p)
    cast_once = objects.kind == "mesh"
    pad_body = sm.pad_body
    step_len = p.speed * p.timestep

    def rollout(k, a0, a1):
        a0, a1 = jnp.asarray(a0, dtype), jnp.asarray(a1, dtype)
        s = socket_of(objects, a0, a1)
        m = mx.replace(**{name: f[k, s] for name, f in fields.items()})
        pos, quat, inward, travel = start_pose(objects, a0, a1, p)
        d = mjx.make_data(m)
        d = d.replace(qpos=d.qpos.at[0:3].set(pos).at[3:7].set(quat),
                      qvel=d.qvel.at[0:3].set(p.speed * inward),
                      mocap_pos=d.mocap_pos.at[0].set(pos), mocap_quat=d.mocap_quat.at[0].set(quat))
        d = mjx.forward(m, d)
        T = p.taxels
        if cast_once:   # mesh sets: the rays are cast at the start only (module docstring)
            dist0 = taxel_distances(m, d, pad_body, p)
            image = lambda d: pressure_of_distances(
                shifted_distances(dist0, jnp.dot(d.xpos[pad_body] - pos, inward)), p)
        else:
            image = lambda d: pressure_image(m, d, pad_body, p)
        init = (d, jnp.zeros((T, T), dtype), jnp.concatenate([pos, quat]), jnp.int32(0), jnp.int32(0))
        if cast_once:
            init = init + (d.xmat[pad_body],)

        def body(carry, t):
            d, img, pose, reason, steps = carry[:5]
            live = reason == 0
            moved = jnp.minimum((t + 1) * step_len, travel + p.block_lag)
            target = jnp.where(live, pos + moved * inward, d.mocap_pos[0])
            d = mjx.step(m, d.replace(mocap_pos=d.mocap_pos.at[0].set(target)))
            new_img = image(d)
            lag = jnp.linalg.norm(d.mocap_pos[0] - d.xpos[pad_body])
            done = jnp.dot(d.xpos[pad_body] - pos, inward) >= travel
            now = jnp.where(new_img.sum() >= p.threshold, CONTACT,
                            jnp.where(done, LIMIT, jnp.where(lag > p.block_lag, BLOCKED, 0)))
            stop = live & (now > 0)
            img = jnp.where(stop, new_img, img)
            pose = jnp.where(stop, jnp.concatenate([d.xpos[pad_body], d.xquat[pad_body]]), pose)
            reason = jnp.where(stop, now, reason).astype(jnp.int32)
            steps = jnp.where(live, t + 1, steps).astype(jnp.int32)
            out = (d, img, pose, reason, steps)
            if cast_once:
                out = out + (jnp.where(stop, d.xmat[pad_body], carry[5]),)
            return out, None

        carry, _ = jax.lax.scan(body, init, jnp.arange(n, dtype=jnp.int32))
        d, img, pose, reason, steps = carry[:5]
        if cast_once:   # the recorded image: the rays cast again at the recorded pose, exact
            exact = pressure_of_distances(taxel_distances(m, d, pad_body, p, pos=pose[:3], rot=carry[5]), p)
            img = jnp.where(reason > 0, exact, img)
        return img, pose, reason, steps

    return rollout


@functools.lru_cache(maxsize=32)
def make_batched(objects: ObjectSet, p: SimParams) -> Callable:
    """A jitted (k[B], a0[B], a1[B]) -> (pressure [B,T,T], pose [B,7], reason [B], steps [B]); one per
    (object set, parameters) and process, so rebuilding a table does not recompile.

    The batch axis is sharded over all local devices (B must be a multiple of their number): on a CPU
    with `--xla_force_host_platform_device_count` (the CLI sets it to the core count) each core runs
    its share; glances are independent, so the result does not depend on the device count."""
    mesh = Mesh(np.array(jax.local_devices()), ("batch",))
    sharded = NamedSharding(mesh, PartitionSpec("batch"))
    return jax.jit(jax.vmap(make_rollout(objects, p)), in_shardings=(sharded,) * 3, out_shardings=sharded)


def programs(objects: ObjectSet, per_object: bool | None = None) -> list[tuple[ObjectSet, np.ndarray]]:
    """The compiled rollouts a table build runs: (the set one program simulates, the indices of its
    objects in `objects`). One program for the composite and HAM sets (their slots batch); one per
    object for a mesh set (`per_object`, default on: which mesh a geom uses does not batch, so one
    program for the whole set would test the pad against every piece of every object at every step;
    docs/ycb.md measures the two)."""
    K = objects.num_objects
    if per_object is None:
        per_object = objects.kind == "mesh"
    if per_object and objects.kind == "mesh" and K > 1:
        return [(single_object(objects, k), np.array([k])) for k in range(K)]
    return [(objects, np.arange(K))]


def program_chunk(glances: int, chunk: int) -> int:
    """The compiled batch size of a program running `glances` glances in chunks of at most `chunk`: a
    multiple of the device count (one compiled shape per program; the last chunk is padded)."""
    ndev = jax.local_device_count()
    return -(-max(1, min(chunk, glances)) // ndev) * ndev


def _run_chunks(fn, kk, a0, a1, chunk: int, progress) -> dict[str, list[np.ndarray]]:
    out = {"pressure": [], "pose": [], "reason": [], "steps": []}
    for start in range(0, kk.size, chunk):
        sl = slice(start, min(start + chunk, kk.size))
        k, b0, b1 = kk[sl], a0[sl], a1[sl]
        pad = chunk - k.size  # keep one compiled shape: pad the last chunk, drop the padding after
        if pad:
            k, b0, b1 = (np.concatenate([v, np.repeat(v[-1:], pad)]) for v in (k, b0, b1))
        res = jax.device_get(fn(jnp.asarray(k, jnp.int32), b0, b1))
        for name, v in zip(out, res):
            out[name].append(np.asarray(v)[: chunk - pad])
        if progress:
            progress(chunk - pad)
    return out


def run_glances(objects: ObjectSet, grid: int, p: SimParams, *, chunk: int = 2048,
                progress: Callable[[int], None] | None = None, per_object: bool | None = None) -> dict[str, np.ndarray]:
    """Every object x every grid cell, in chunks of `chunk` glances through one compiled function per
    program (`programs`).

    Returns numpy arrays pressure [K, G, G, T, T], pose [K, G, G, 7], reason and steps [K, G, G].
    """
    g = glance_grid(objects, grid, p)
    ax0, ax1 = g.axes()
    parts = []
    for sub, ks in programs(objects, per_object):
        kk, ii, jj = np.meshgrid(np.arange(ks.size), np.arange(grid), np.arange(grid), indexing="ij")
        kk, ii, jj = kk.ravel(), ii.ravel(), jj.ravel()
        out = _run_chunks(make_batched(sub, p), kk, ax0[ii], ax1[jj], program_chunk(kk.size, chunk), progress)
        parts.append({name: np.concatenate(v).reshape((ks.size, grid, grid) + v[0].shape[1:])
                      for name, v in out.items()})
    return {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}


def run_glance_points(objects: ObjectSet, k, a0, a1, p: SimParams) -> dict[str, np.ndarray]:
    """Glances at explicit parameter points (object index k[i] at (a0[i], a1[i])), e.g. socket centres."""
    k, a0, a1 = np.asarray(k), np.asarray(a0, float), np.asarray(a1, float)
    res = {}
    for sub, ks in programs(objects):
        sel = np.isin(k, ks)
        if not sel.any():
            continue
        local = np.searchsorted(ks, k[sel])
        n, pad = int(sel.sum()), -int(sel.sum()) % jax.local_device_count()
        out = _run_chunks(make_batched(sub, p), local, a0[sel], a1[sel], n + pad, None)
        for name, v in out.items():
            res.setdefault(name, np.zeros((k.size,) + v[0].shape[1:], v[0].dtype))[sel] = v[0]
    return res
