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
    """The glance-parameter grid of an object set: axis names, physical ranges and cells per axis.

    A plain axis holds `cells` points from `lo` to `hi`, both ends included. A periodic axis (the
    mesh sets' yaw phi: a square pad repeats every 90 degrees) holds `cells` points from `lo` up to
    but not including `hi` = lo + period, so the table records no pose twice."""

    names: tuple[str, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    cells: tuple[int, ...]
    periodic: tuple[bool, ...] = ()

    @property
    def size(self) -> int:
        """Cells on the first axis (every axis of a square 2-parameter grid)."""
        return self.cells[0]

    def is_periodic(self, i: int) -> bool:
        return bool(self.periodic) and self.periodic[i]

    def axes(self) -> list[np.ndarray]:
        return [np.linspace(self.lo[i], self.hi[i], n, endpoint=not self.is_periodic(i))
                for i, n in enumerate(self.cells)]


PHI_PERIOD_DEG = 90.0   # a square pad's contact footprint repeats every quarter turn


def default_phi_cells(grid: int, p: SimParams) -> int:
    """The phi cells a mesh set gets for a one-int `--grid G`: as many as make the pad's corner (its
    farthest point from the centre) move about one x/y cell pitch per phi cell, rounded, at least 1
    (1: no phi axis). G = 5 -> 1, 7 -> 2, 13 -> 4, 31 -> 9, 61 -> 18 at the default SimParams."""
    corner = p.half_width * math.sqrt(2.0)
    arc = corner * math.radians(PHI_PERIOD_DEG)
    return max(1, round(arc * (grid - 1) / (2.0 * p.extent)))


def grid_cells(objects: ObjectSet, grid, p: SimParams) -> tuple[int, ...]:
    """Cells per glance parameter of a `grid` spec: one int G (G per axis of a 2-parameter set; a mesh
    set G, G and `default_phi_cells(G)` phi cells) or a tuple per axis ((gx, gy) or (gx, gy, gphi) for
    a mesh set, gphi = 1 meaning no phi axis). Raises ValueError on a spec the set has no axes for."""
    if isinstance(grid, (int, np.integer)) and not isinstance(grid, bool):
        grid = int(grid)
        if objects.kind == "mesh":
            return (grid, grid) + ((n,) if (n := default_phi_cells(grid, p)) > 1 else ())
        return (grid, grid)
    cells = tuple(int(g) for g in grid)
    if objects.kind == "mesh" and len(cells) == 3:
        return cells if cells[2] > 1 else cells[:2]
    if len(cells) != 2:
        raise ValueError(f"grid: the {objects.name} set has 2 glance parameters "
                         f"({'x, y' if objects.kind != 'ham' else 'x, phi'}"
                         f"{'; a mesh set takes x, y, phi' if objects.kind == 'mesh' else ''}), "
                         f"got {len(cells)} cell counts")
    return cells


def glance_grid(objects: ObjectSet, grid, p: SimParams) -> GlanceGrid:
    cells = grid_cells(objects, grid, p)
    if objects.kind in ("composite", "mesh"):
        g = GlanceGrid(("x", "y"), (-p.extent, -p.extent), (p.extent, p.extent), cells[:2])
        if len(cells) == 3:
            half = math.radians(PHI_PERIOD_DEG) / 2.0
            g = GlanceGrid(("x", "y", "phi"), g.lo + (-half,), g.hi + (half,), cells, (False, False, True))
        return g
    phi = math.radians(p.ham_phi_deg)
    return GlanceGrid(("x", "phi"), (-p.ham_x, -phi), (p.ham_x, phi), cells)


def start_pose(objects: ObjectSet, a0, a1, p: SimParams, a2=None):
    """Pad start position, quaternion (w, x, y, z), inward unit normal and travel to the lower limit.
    `a2`: a mesh set's third parameter, the pad's yaw phi about the vertical (None: phi = 0)."""
    lift = p.skin + p.pad_half_thickness  # pad centre above its skin surface
    if objects.kind in ("composite", "mesh"):
        z_start, z_limit = vertical_span(objects, p)
        pos = jnp.stack([a0, a1, jnp.asarray(z_start + lift, a0.dtype)])
        if a2 is None:
            quat = jnp.array([1.0, 0.0, 0.0, 0.0], a0.dtype)
        else:
            z = jnp.zeros_like(a2)
            quat = jnp.stack([jnp.cos(a2 / 2), z, z, jnp.sin(a2 / 2)])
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
    """rollout(k, a0, a1[, a2]) -> (pressure [T, T], pose [7], reason, steps) for one glance; vmap it.
    a2 (mesh sets only) is the pad's yaw; without it the program is the 2-parameter one, unchanged."""
    sm = sm or slot_model(objects, p)
    mx = mjx.put_model(sm.model)
    dtype = mx.geom_pos.dtype
    fields = _slot_fields(sm, dtype)
    n = num_steps(objects, p)
    cast_once = objects.kind == "mesh"
    pad_body = sm.pad_body
    step_len = p.speed * p.timestep

    def rollout(k, a0, a1, *a2):
        a0, a1 = jnp.asarray(a0, dtype), jnp.asarray(a1, dtype)
        a2 = jnp.asarray(a2[0], dtype) if a2 else None
        s = socket_of(objects, a0, a1)
        m = mx.replace(**{name: f[k, s] for name, f in fields.items()})
        pos, quat, inward, travel = start_pose(objects, a0, a1, p, a2)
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
def make_batched(objects: ObjectSet, p: SimParams, num_params: int = 2) -> Callable:
    """A jitted (k[B], a0[B], a1[B][, a2[B]]) -> (pressure [B,T,T], pose [B,7], reason [B], steps [B]);
    one per (object set, parameters, parameter count) and process, so rebuilding a table does not
    recompile.

    The batch axis is sharded over all local devices (B must be a multiple of their number): on a CPU
    with `--xla_force_host_platform_device_count` (the CLI sets it to the core count) each core runs
    its share; glances are independent, so the result does not depend on the device count."""
    mesh = Mesh(np.array(jax.local_devices()), ("batch",))
    sharded = NamedSharding(mesh, PartitionSpec("batch"))
    return jax.jit(jax.vmap(make_rollout(objects, p)), in_shardings=(sharded,) * (1 + num_params),
                   out_shardings=sharded)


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


def _run_chunks(fn, kk, params, chunk: int, progress) -> dict[str, list[np.ndarray]]:
    """`params`: one array of glance-parameter values per axis, each as long as `kk`."""
    out = {"pressure": [], "pose": [], "reason": [], "steps": []}
    for start in range(0, kk.size, chunk):
        sl = slice(start, min(start + chunk, kk.size))
        k, bs = kk[sl], [a[sl] for a in params]
        pad = chunk - k.size  # keep one compiled shape: pad the last chunk, drop the padding after
        if pad:
            k, *bs = (np.concatenate([v, np.repeat(v[-1:], pad)]) for v in (k, *bs))
        res = jax.device_get(fn(jnp.asarray(k, jnp.int32), *bs))
        for name, v in zip(out, res):
            out[name].append(np.asarray(v)[: chunk - pad])
        if progress:
            progress(chunk - pad)
    return out


def run_glances(objects: ObjectSet, grid, p: SimParams, *, chunk: int = 2048,
                progress: Callable[[int], None] | None = None, per_object: bool | None = None) -> dict[str, np.ndarray]:
    """Every object x every grid cell, in chunks of `chunk` glances through one compiled function per
    program (`programs`); `grid` as `grid_cells` reads it.

    Returns numpy arrays pressure [K, *cells, T, T], pose [K, *cells, 7], reason and steps [K, *cells].
    """
    g = glance_grid(objects, grid, p)
    axes = g.axes()
    parts = []
    for sub, ks in programs(objects, per_object):
        idx = [v.ravel() for v in np.meshgrid(np.arange(ks.size), *(np.arange(n) for n in g.cells), indexing="ij")]
        kk, cells = idx[0], idx[1:]
        out = _run_chunks(make_batched(sub, p, len(axes)), kk, [ax[i] for ax, i in zip(axes, cells)],
                          program_chunk(kk.size, chunk), progress)
        parts.append({name: np.concatenate(v).reshape((ks.size,) + g.cells + v[0].shape[1:])
                      for name, v in out.items()})
    return {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}


def run_glance_points(objects: ObjectSet, k, a0, a1, p: SimParams, a2=None) -> dict[str, np.ndarray]:
    """Glances at explicit parameter points (object index k[i] at (a0[i], a1[i]), a mesh set's yaw
    a2[i] if given), e.g. socket centres."""
    k, a0, a1 = np.asarray(k), np.asarray(a0, float), np.asarray(a1, float)
    axes = [a0, a1] + ([] if a2 is None else [np.asarray(a2, float)])
    res = {}
    for sub, ks in programs(objects):
        sel = np.isin(k, ks)
        if not sel.any():
            continue
        local = np.searchsorted(ks, k[sel])
        n, pad = int(sel.sum()), -int(sel.sum()) % jax.local_device_count()
        out = _run_chunks(make_batched(sub, p, len(axes)), local, [a[sel] for a in axes], n + pad, None)
        for name, v in out.items():
            res.setdefault(name, np.zeros((k.size,) + v[0].shape[1:], v[0].dtype))[sel] = v[0]
    return res
