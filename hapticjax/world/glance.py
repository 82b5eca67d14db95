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

The build's rollout does not run that scan: under vmap every lane would run every step, also after its
glance stopped and through a free descent that is the same for every glance until the pad comes within
reach of the object. It skips the free descent (simulated once per set on the bare rig) and ends in a
while loop when the chunk's last glance stops; the fixed-length scan stays as `reference=True`
(make_rollout; docs/performance.md "Table build"). The composite set's build runs the same glances
through `compact.make_compact`, which casts the taxel rays only for the glances whose pad has left its
straight descent (the same tables, bit for bit on the grid-61 one, at ~2-2.6x the rate on a CPU).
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
from hapticjax.world.scene import SlotModel, rig_model, single_object, slot_model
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

# XLA compile options for the MJX rollout programs (`jax.jit`'s compiler_options); None: the process's
# XLA_FLAGS alone, as the CLI runs them. The test suite compiles everything at LLVM level 0 (its programs
# compile far longer than they run) but sets level 1 here: a rollout runs far longer than it compiles
# (the HAM grid-4 build and its reference, 2-core CPU: 195 s at level 0, 141 s at level 1).
COMPILER_OPTIONS: dict | None = None


def rollout_jit(fn: Callable, **kw) -> Callable:
    """jax.jit with COMPILER_OPTIONS, read when the program is made."""
    return jax.jit(fn, compiler_options=COMPILER_OPTIONS, **kw)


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


def uses_reference(objects: ObjectSet, reference: bool | None = None) -> bool:
    """Whether a build of `objects` runs the reference scan: `reference` when given (True or False, for
    checks and measurements), else the set's default. Mesh sets default to it: with the while loop two
    apple cells of the (4, 4, 2) pair table at yaw -45 deg stopped 0.51 mm from it (skip or none;
    docs/performance.md "Table build"). An explicit False runs the fast rollout on a mesh set too
    (before 2026-12-20 it ran the reference scan there, so experiments/table_speed.py's mesh-set
    variants all timed the reference under their own names)."""
    return objects.kind == "mesh" if reference is None else bool(reference)


def make_rollout(objects: ObjectSet, p: SimParams, sm: SlotModel | None = None, *,
                 reference: bool | None = None, skip: bool = True) -> Callable:
    """rollout(k, a0, a1[, a2]) -> (pressure [T, T], pose [7], reason, steps) for one glance; vmap it.
    a2 (mesh sets only) is the pad's yaw; without it the program is the 2-parameter one, unchanged.

    Default: a `lax.while_loop` that ends when the glance stops, and a vertical glance (the composite
    set; mesh sets run the reference scan by default, below) starts it where its free descent can first bring the pad within reach of the object
    (`free_descent`, `_skip_steps`). A HAM glance is tilted and starts at its start pose: its free
    descent is the vertical one turned, which rounds differently (one cell of the grid-7 table stopped
    a step apart when it was skipped). `reference` as `uses_reference` reads it; True: the original fixed-length
    `lax.scan` over `num_steps` from the start pose, every step run (tests/test_glance_speed.py holds
    the two equal; docs/performance.md "Table build" measures them). `skip=False` (measurements
    only): the while loop from the start pose, no step skipped."""
    sm = sm or slot_model(objects, p)
    mx = mjx.put_model(sm.model)
    dtype = mx.geom_pos.dtype
    fields = _slot_fields(sm, dtype)
    n = num_steps(objects, p)
    cast_once = objects.kind == "mesh"
    pad_body = sm.pad_body
    step_len = p.speed * p.timestep
    reference = uses_reference(objects, reference)
    skip = skip and not reference and objects.kind != "ham"   # HAM: tilted glances (docstring)
    free = free_descent(objects, p) if skip else None
    slots, types = jnp.asarray(sm.slot_ids), sm.model.geom_type[sm.slot_ids]

    def rollout(k, a0, a1, *a2):
        a0, a1 = jnp.asarray(a0, dtype), jnp.asarray(a1, dtype)
        a2 = jnp.asarray(a2[0], dtype) if a2 else None
        s = socket_of(objects, a0, a1)
        m = mx.replace(**{name: f[k, s] for name, f in fields.items()})
        pos, quat, inward, travel = start_pose(objects, a0, a1, p, a2)
        d = start_data(m, pos, quat, inward, p)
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

        if reference:
            carry, _ = jax.lax.scan(body, init, jnp.arange(n, dtype=jnp.int32))
        else:
            t0 = jnp.int32(0)
            if skip:
                d, t0 = skipped_start(m, d, slots, types, pos, quat, inward, travel, free, p)
                init = (d,) + init[1:]
            cond = lambda c: (c[0][3] == 0) & (c[1] < n)
            step = lambda c: (body(c[0], c[1])[0], c[1] + 1)
            carry, _ = jax.lax.while_loop(cond, step, (init, t0))
        d, img, pose, reason, steps = carry[:5]
        if cast_once:   # the recorded image: the rays cast again at the recorded pose, exact
            exact = pressure_of_distances(taxel_distances(m, d, pad_body, p, pos=pose[:3], rot=carry[5]), p)
            img = jnp.where(reason > 0, exact, img)
        return img, pose, reason, steps

    return rollout


def start_data(m, pos, quat, inward, p: SimParams):
    """The MJX data of a glance at its start: the pad (and its target) at (pos, quat), moving inward at
    the lowering speed, kinematics computed (make_rollout, the free descent, compact.make_compact)."""
    d = mjx.make_data(m)
    d = d.replace(qpos=d.qpos.at[0:3].set(pos).at[3:7].set(quat),
                  qvel=d.qvel.at[0:3].set(p.speed * inward),
                  mocap_pos=d.mocap_pos.at[0].set(pos), mocap_quat=d.mocap_quat.at[0].set(quat))
    return mjx.forward(m, d)


def skipped_start(m, d, slots, types, pos, quat, inward, travel, free: FreeDescent, p: SimParams):
    """(data, t0): the start data `d` of a vertical glance moved to the step t0 its free descent may
    skip to (`_skip_steps`, `_free_state`)."""
    rot = _quat_mat(quat)
    t0 = _skip_steps(m, slots, types, pos, rot, free, p)
    return _free_state(d, free, t0, pos, quat, rot, inward, travel, p), t0


def skipped_steps(objects: ObjectSet, p: SimParams, k, a0, a1, a2=None) -> np.ndarray:
    """The steps the default rollout skips for glances (k[i], a0[i], a1[i][, a2[i]]): one program for
    the set (all its objects' slots), for measurements and tests (zeros for the HAM set: its glances skip none)."""
    if objects.kind == "ham":
        return np.zeros(np.shape(k), np.int32)
    sm = slot_model(objects, p)
    mx = mjx.put_model(sm.model)
    dtype = mx.geom_pos.dtype
    fields, free, slots = _slot_fields(sm, dtype), free_descent(objects, p), jnp.asarray(sm.slot_ids)
    types = sm.model.geom_type[sm.slot_ids]

    def one(k, a0, a1, *a2):
        a0, a1 = jnp.asarray(a0, dtype), jnp.asarray(a1, dtype)
        m = mx.replace(**{name: f[k, socket_of(objects, a0, a1)] for name, f in fields.items()})
        pos, quat, _, _ = start_pose(objects, a0, a1, p, jnp.asarray(a2[0], dtype) if a2 else None)
        return _skip_steps(m, slots, types, pos, _quat_mat(quat), free, p)

    args = [np.asarray(k, np.int32), np.asarray(a0, float), np.asarray(a1, float)]
    args += [] if a2 is None else [np.asarray(a2, float)]
    return np.asarray(rollout_jit(jax.vmap(one))(*args))


# ------------------------------------------------------------------------- the skipped free descent


SKIP_MARGIN = 0.001   # m of clearance, beyond the skin, that a skipped step keeps from every object geom
SKIP_BACKOFF = 2      # steps a glance starts before the first one that could touch (or reach the limit)


@dataclasses.dataclass(frozen=True)
class FreeDescent:
    """The glance with nothing in reach, from the vertical start (x = y = 0, identity orientation),
    as the state entering each step t = 0..n: every glance of the set follows it until an object
    comes within reach, rotated and shifted to its own start (gravity is compensated, so the pad's
    motion does not depend on its orientation or position).

    qpos [n+1, 7], qvel [n+1, 6], qacc_warmstart [n+1, 6], time [n+1]; `depth[t]`: the pad's travel
    along its normal at step t's sensing pose; `last`: the steps a glance may skip at most (the first
    step at which the free pad would reach the lower limit or lag its target by block_lag)."""

    qpos: np.ndarray
    qvel: np.ndarray
    qacc_warmstart: np.ndarray
    time: np.ndarray
    depth: np.ndarray
    last: int


_FREE: dict = {}


def free_descent(objects: ObjectSet, p: SimParams) -> FreeDescent:
    """The free descent of a set's glances (`FreeDescent`), simulated with MJX on the bare rig (the pad
    and its weld, no object geoms) by the step the rollout runs. Computed once per glance length
    (the set's kind and heights) and process: every per-object program of a mesh set shares it."""
    key = (objects.kind, vertical_span(objects, p) if objects.kind != "ham" else None, p)
    if key not in _FREE:
        _FREE[key] = _free_descent(objects, p)
    return _FREE[key]


def _free_descent(objects: ObjectSet, p: SimParams) -> FreeDescent:
    model = _rig_model(objects.kind, p)
    mx = mjx.put_model(model)
    pad = model.body("pad").id
    dtype = mx.geom_pos.dtype
    n = num_steps(objects, p)
    z = jnp.zeros((), dtype)
    pos, quat, inward, travel = start_pose(objects, z, z, p)   # x = y = 0 (HAM: phi = 0), not turned
    step_len = p.speed * p.timestep

    @rollout_jit
    def run():
        d = start_data(mx, pos, quat, inward, p)

        def body(d, t):
            state = (d.qpos, d.qvel, d.qacc_warmstart, d.time)
            target = pos + jnp.minimum((t + 1) * step_len, travel + p.block_lag) * inward
            d = mjx.step(mx, d.replace(mocap_pos=d.mocap_pos.at[0].set(target)))
            depth = jnp.dot(d.xpos[pad] - pos, inward)
            lag = jnp.linalg.norm(d.mocap_pos[0] - d.xpos[pad])
            return d, state + (depth, lag)

        d, out = jax.lax.scan(body, d, jnp.arange(n, dtype=jnp.int32))
        last = (d.qpos, d.qvel, d.qacc_warmstart, d.time)
        return [jnp.concatenate([o, l[None]]) for o, l in zip(out[:4], last)] + list(out[4:])

    qpos, qvel, qacc, time, depth, lag = (np.asarray(v) for v in run())
    stop = (depth >= travel) | (lag > p.block_lag)
    last = int(np.argmax(stop)) if stop.any() else n
    return FreeDescent(qpos, qvel, qacc, time, depth, last)


def _rig_model(kind: str, p: SimParams) -> mujoco.MjModel:
    model = rig_model(p, kind)
    if model.nq != 7:
        raise AssertionError("free_descent expects the rig's pad on its one free joint")
    return model


def _quat_mat(q):
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])])


def _quat_mul(a, b):
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _rect_distance(a, b, side):
    """2-D distance from each segment a[i] -> b[i] to the square [-side, side]^2 (0 where they meet):
    exact, since for two disjoint convex polygons it is attained at a vertex of one of them."""
    u = b - a
    safe_u = jnp.where(u == 0, 1.0, u)
    t1, t2 = (-side - a) / safe_u, (side - a) / safe_u
    lo = jnp.where(u == 0, jnp.where(jnp.abs(a) <= side, -jnp.inf, jnp.inf), jnp.minimum(t1, t2))
    hi = jnp.where(u == 0, jnp.where(jnp.abs(a) <= side, jnp.inf, -jnp.inf), jnp.maximum(t1, t2))
    meets = jnp.maximum(jnp.max(lo, -1), 0.0) <= jnp.minimum(jnp.min(hi, -1), 1.0)
    point = lambda q: jnp.linalg.norm(jnp.maximum(jnp.abs(q) - side, 0.0), axis=-1)
    corners = jnp.asarray([[side, side], [side, -side], [-side, side], [-side, -side]], a.dtype)
    uu = jnp.maximum(jnp.sum(u * u, -1, keepdims=True), 1e-30)
    tc = jnp.clip(jnp.einsum("sk,csk->sc", u, corners[:, None, :] - a[None]) / uu, 0.0, 1.0)   # [S, 4]
    near = a[:, None, :] + tc[..., None] * u[:, None, :]
    to_corner = jnp.min(jnp.linalg.norm(near - corners[None], axis=-1), -1)
    return jnp.where(meets, 0.0, jnp.minimum(jnp.minimum(point(a), point(b)), to_corner))


def _skip_steps(m, slots, types, pos, rot, free: FreeDescent, p: SimParams):
    """How many steps the glance from (pos, rot) can skip: those at whose sensing pose every object
    geom keeps more than skin + SKIP_MARGIN from the pad box (so no contact, within the pad's margin,
    and no taxel ray shorter than the layer: the image is 0), less SKIP_BACKOFF, at most `free.last`
    less SKIP_BACKOFF. In the pad's start frame (the pad moves along its own -z), a geom's highest
    point over the pad's footprint, widened by that clearance, bounds where it can touch: exact for
    spheres and for capsules lying level, the top of its axis-aligned box (geom_aabb) for the rest
    (boxes, meshes, tilted capsules)."""
    gpos, gquat, aabb, size = m.geom_pos[slots], m.geom_quat[slots], m.geom_aabb[slots], m.geom_size[slots]
    grot = jax.vmap(_quat_mat)(gquat)                                  # [S, 3, 3]
    centre = gpos + jnp.einsum("sij,sj->si", grot, aabb[:, :3])        # world
    rel = jnp.einsum("ij,si->sj", rot, centre - pos)                   # pad start frame: rot.T @ (c - pos)
    half = jnp.einsum("ij,sjk,sk->si", jnp.abs(rot.T), jnp.abs(grot), aabb[:, 3:])
    reach = p.skin + SKIP_MARGIN
    side = p.half_width + reach
    over = (jnp.abs(rel[:, 0]) <= side + half[:, 0]) & (jnp.abs(rel[:, 1]) <= side + half[:, 1])
    top = jnp.where(over, rel[:, 2] + half[:, 2], -jnp.inf)           # the box bound
    # spheres and capsules: the axis segment (a point for a sphere) in the pad frame, radius size[0]
    centre_p = jnp.einsum("ij,si->sj", rot, gpos - pos)
    axis = jnp.einsum("ij,si->sj", rot, grot[:, :, 2])
    hl = jnp.where(jnp.asarray(types) == CAPSULE, size[:, 1], 0.0)
    a, b = centre_p - hl[:, None] * axis, centre_p + hl[:, None] * axis
    r = size[:, 0]
    dist = _rect_distance(a[:, :2], b[:, :2], side)
    round_top = jnp.where(dist <= r, centre_p[:, 2] + jnp.sqrt(jnp.maximum(r * r - dist * dist, 0.0)), -jnp.inf)
    level = (jnp.asarray(types) == SPHERE) | ((jnp.asarray(types) == CAPSULE) & (jnp.abs(axis[:, 2]) < 1e-6))
    top = jnp.where(level, jnp.minimum(round_top, top), top)
    first = jnp.min(-top - p.pad_half_thickness - reach)              # the travel at which one can touch
    depth = jnp.asarray(free.depth[: free.last], rel.dtype)
    safe = jnp.sum(depth < first).astype(jnp.int32)                    # depth rises step by step
    return jnp.maximum(jnp.minimum(safe, free.last) - SKIP_BACKOFF, 0).astype(jnp.int32)


SPHERE, CAPSULE = int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_CAPSULE)


def _free_state(d, free: FreeDescent, t0, pos, quat, rot, inward, travel, p: SimParams):
    """`d` (the glance's start data) advanced to the state entering step t0 of its free descent; `d`
    itself at t0 = 0. Vertical glances only: they all start at the free descent's height, whose z is
    taken as it is, and a turn about the vertical leaves its z rows exact, so the state is the one the
    glance's own descent reaches up to rounding (the tables agree bit for bit on the grid-7 composite
    and (5, 5, 2) tuna-can/apple grids; on grid 13, 76 of 2,197 cells differ by <= 3e-7 m in pose and
    2.3e-4 in a taxel, same stop and step: tests/test_glance_speed.py, docs/performance.md)."""
    dtype = d.qpos.dtype
    qpos, qvel, qacc = (jnp.asarray(a, dtype)[t0] for a in (free.qpos, free.qvel, free.qacc_warmstart))
    start = jnp.asarray(free.qpos[0, :3], dtype)
    xyz = (pos + rot @ (qpos[:3] - start)).at[2].set(qpos[2])
    lin = lambda v: jnp.concatenate([rot @ v[:3], v[3:6]])   # free joint: linear in world, angular local
    target = pos + jnp.minimum(t0 * (p.speed * p.timestep), travel + p.block_lag) * inward
    moved_d = d.replace(qpos=jnp.concatenate([xyz, _quat_mul(quat, qpos[3:7])]), qvel=lin(qvel),
                        qacc_warmstart=lin(qacc), time=jnp.asarray(free.time, d.time.dtype)[t0],
                        mocap_pos=d.mocap_pos.at[0].set(target))
    return jax.tree.map(lambda a, b: jnp.where(t0 > 0, a, b), moved_d, d)


def make_batched(objects: ObjectSet, p: SimParams, num_params: int = 2, reference: bool | None = None,
                 skip: bool = True, compact: bool = True) -> Callable:
    """The program a table build of `objects` runs (batched_rollout), its options normalised first: a
    mesh set's default build is the reference one (uses_reference), so every caller of a mesh set (the build,
    run_glance_points, the table bench) gets the one compiled program under one cache key; the
    composite set's default build is the compact rollout (`uses_compact`)."""
    ref = uses_reference(objects, reference)
    skip = skip and not ref
    return batched_rollout(objects, p, num_params, ref, skip, uses_compact(objects, ref, skip, compact))


def uses_compact(objects: ObjectSet, reference: bool | None = None, skip: bool = True, compact: bool = True) -> bool:
    """Whether a build runs `compact.make_compact` (the rays cast only for the glances that have left
    their straight descent): the composite set's default build. HAM glances are tilted and keep their
    start (make_rollout); mesh sets run the reference scan by default (uses_reference) and the
    per-glance while loop when asked for the fast one."""
    return bool(compact) and skip and not uses_reference(objects, reference) and objects.kind == "composite"


@functools.lru_cache(maxsize=32)
def batched_rollout(objects: ObjectSet, p: SimParams, num_params: int = 2, reference: bool = False,
                    skip: bool = True, compact: bool = False) -> Callable:
    """A jitted (k[B], a0[B], a1[B][, a2[B]]) -> (pressure [B,T,T], pose [B,7], reason [B], steps [B]);
    one per (object set, parameters, parameter count, variant) and process, so rebuilding a table does
    not recompile. The variant as asked (make_rollout's `reference`, `skip`; `compact`: the composite
    set's compact rollout, hapticjax/world/compact.py), not normalised: measurements
    (experiments/table_speed.py) time every variant; builds go through make_batched.

    The batch axis is sharded over all local devices (B must be a multiple of their number): on a CPU
    with `--xla_force_host_platform_device_count` (the CLI sets it to the core count) each core runs
    its share; glances are independent, so the result does not depend on the device count."""
    if compact:
        from hapticjax.world.compact import compact_rollout  # noqa: PLC0415 (compact imports this module)
        if num_params != 2 or reference or not skip:
            raise ValueError("the compact rollout is the skipping, 2-parameter composite build")
        return compact_rollout(objects, p)
    mesh = Mesh(np.array(jax.local_devices()), ("batch",))
    sharded = NamedSharding(mesh, PartitionSpec("batch"))
    return rollout_jit(jax.vmap(make_rollout(objects, p, reference=reference, skip=skip)), in_shardings=(sharded,) * (1 + num_params),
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
                progress: Callable[[int], None] | None = None, per_object: bool | None = None,
                reference: bool | None = None, skip: bool = True, sort: bool = True,
                compact: bool = True) -> dict[str, np.ndarray]:
    """Every object x every grid cell, in chunks of `chunk` glances through one compiled function per
    program (`programs`); `grid` as `grid_cells` reads it. `reference` (`uses_reference`): None, the
    set's default; True, the reference rollout (make_rollout); False, the fast one even on a mesh set
    (checks and measurements); `skip=False`, `sort=False`: the default rollout without
    its skip, the chunks in grid order; `compact=False`: the composite set's build with make_rollout's
    per-glance loop, rays cast every step (measurements and checks only).

    The default rollout's chunk runs until its slowest glance stops, so the glances go to the chunks in
    the order of the steps they skip (`skipped_steps`): glances that come within reach of the object
    at the same height share a chunk (docs/performance.md "Table build" measures it). Glances are
    independent, so the order changes nothing in the table.

    Returns numpy arrays pressure [K, *cells, T, T], pose [K, *cells, 7], reason and steps [K, *cells].
    """
    g = glance_grid(objects, grid, p)
    axes = g.axes()
    parts = []
    for sub, ks in programs(objects, per_object):
        ref = uses_reference(sub, reference)     # a mesh set's default build is the reference one (unsorted)
        idx = [v.ravel() for v in np.meshgrid(np.arange(ks.size), *(np.arange(n) for n in g.cells), indexing="ij")]
        kk, cells = idx[0], idx[1:]
        params = [ax[i] for ax, i in zip(axes, cells)]
        order = np.arange(kk.size)
        if sort and skip and not ref and sub.kind != "ham":
            order = np.argsort(skipped_steps(sub, p, kk, *params), kind="stable")
        out = _run_chunks(make_batched(sub, p, len(axes), reference, skip, compact), kk[order], [a[order] for a in params],
                          program_chunk(kk.size, chunk), progress)
        back = np.argsort(order)
        parts.append({name: np.concatenate(v)[back].reshape((ks.size,) + g.cells + v[0].shape[1:])
                      for name, v in out.items()})
    return {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}


def run_glance_points(objects: ObjectSet, k, a0, a1, p: SimParams, a2=None, *,
                      reference: bool | None = None) -> dict[str, np.ndarray]:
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
        out = _run_chunks(make_batched(sub, p, len(axes), reference), local, [a[sel] for a in axes], n + pad, None)
        for name, v in out.items():
            res.setdefault(name, np.zeros((k.size,) + v[0].shape[1:], v[0].dtype))[sel] = v[0]
    return res
