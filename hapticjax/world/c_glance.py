"""A mesh set's glances in plain C MuJoCo (mj_step, mj_ray): the default mesh-table build on any machine.

Why: MJX on a CPU runs ~18 mesh glances/s on 2 cores, so the default YCB table (103,788 glances) takes
~2 h there (docs/ycb.md); C MuJoCo runs the same glance in a few milliseconds (and on a GPU machine's
16 cores builds that table in 39 s, where MJX on its GPU took 243 s). It simulates the model
the MJX build simulates (the rig and object k's convex pieces, `reference.reference_model`) and
follows `glance.make_rollout`'s reference scan
step for step: the same start (`glance.start_pose`), the same moving target, the rays cast once at
the start and shifted along the pad normal in between, the same three stop tests in the same order,
the image cast again at the recorded pose. What differs is the engine: C MuJoCo's collision and
solver in float64 where MJX runs its own in float32 (docs/ycb.md "The CPU build" measures the two
tables against each other). Glances go to worker processes (one per core), in blocks of one object.
"""

from __future__ import annotations

import functools
import math
import os
import pickle
import signal
import subprocess
import sys
import threading
import traceback
from pathlib import Path
from typing import Callable

import mujoco
import numpy as np

from hapticjax.world.glance import BLOCKED, CONTACT, LIMIT, glance_grid, num_steps, vertical_span
from hapticjax.world.objects import ObjectSet
from hapticjax.world.params import SimParams
from hapticjax.world.reference import reference_model
from hapticjax.world.tactile import taxel_offsets

BLOCK = 512   # glances per task a worker process runs (progress granularity)


@functools.lru_cache(maxsize=4)
def object_model(objects: ObjectSet, k: int, p: SimParams) -> tuple[mujoco.MjModel, int]:
    """(model, pad body id): the rig with mesh object k's pieces in place (reference.reference_model).
    Not the slot model with its fields moved, as MJX runs it: C MuJoCo culls collision pairs by
    bounding volumes it computes when compiling, where the slots sit parked below the rig."""
    if objects.kind != "mesh":
        raise ValueError(f"the C MuJoCo build is for mesh sets; {objects.name!r} is a {objects.kind} set")
    m = reference_model(objects, k, p, with_tactile=False)
    return m, m.body("pad").id


def glance(m: mujoco.MjModel, d: mujoco.MjData, pad: int, pos: np.ndarray, quat: np.ndarray,
           inward: np.ndarray, travel: float, n: int, p: SimParams):
    """(pressure [T, T], pose [7], reason, steps) of one glance from (pos, quat); glance.make_rollout's
    reference scan in C MuJoCo (module docstring)."""
    mujoco.mj_resetData(m, d)
    d.qpos[0:3], d.qpos[3:7], d.qvel[0:3] = pos, quat, p.speed * inward
    d.mocap_pos[0], d.mocap_quat[0] = pos, quat
    mujoco.mj_forward(m, d)
    dist0 = cast(m, d, pad, pos, d.xmat[pad].reshape(3, 3), p)
    depth = 2.0 * p.pad_half_thickness + p.skin
    hit = dist0 >= 0.0
    # pressure after the pad moved s along its normal: sum of clip((s - a) / skin, 0, 1) over the hits
    # (tactile.shifted_distances then pressure_of_distances); zero while s < the first a
    a = dist0[hit] - depth
    first = a.min() if a.size else math.inf
    step_len = p.speed * p.timestep
    xpos, mocap = d.xpos[pad], d.mocap_pos[0]
    for t in range(n):
        moved = min((t + 1) * step_len, travel + p.block_lag)
        mocap[:] = pos + moved * inward
        mujoco.mj_step(m, d)
        if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number:
            # C MuJoCo reset the data (MJX has no such reset): what it records now means nothing
            raise RuntimeError(f"C MuJoCo found the simulation unstable at step {t + 1} of the glance from "
                               f"{np.round(pos, 4).tolist()} (mjWARN_BADQACC); build this table with MJX "
                               "(--backend mjx)")
        # after mj_step xpos holds the kinematics of the step's start, as after mjx.step
        s = float(np.dot(xpos - pos, inward))
        if s >= first and np.clip((s - a) / p.skin, 0.0, 1.0).sum() >= p.threshold:
            reason = CONTACT
        elif s >= travel:
            reason = LIMIT
        elif np.linalg.norm(mocap - xpos) > p.block_lag:
            reason = BLOCKED
        else:
            continue
        rot = d.xmat[pad].reshape(3, 3).copy()
        pose = np.concatenate([xpos, d.xquat[pad]])
        dist = cast(m, d, pad, pose[:3], rot, p)   # the recorded image, cast at the recorded pose
        pen = np.where(dist >= 0.0, depth - dist, 0.0)
        img = np.clip(pen / p.skin, 0.0, 1.0).reshape(p.taxels, p.taxels)
        return img, pose, reason, t + 1
    return np.zeros((p.taxels, p.taxels)), np.concatenate([pos, quat]), 0, n


def cast(m: mujoco.MjModel, d: mujoco.MjData, pad: int, pos: np.ndarray, rot: np.ndarray,
         p: SimParams) -> np.ndarray:
    """[T*T] taxel ray distances for the pad at (pos, rot) (tactile.taxel_distances in C: every geom
    group, static geoms included, the pad's body excluded; -1: no hit)."""
    origins = pos + taxel_offsets(p) @ rot.T
    down = -rot[:, 2].copy()
    geomid = np.zeros(1, np.int32)
    return np.array([mujoco.mj_ray(m, d, o, down, None, 1, pad, geomid) for o in origins])


def start_poses(objects: ObjectSet, values: list[np.ndarray], p: SimParams):
    """(pos [B, 3], quat [B, 4], inward [3], travel) of a mesh set's vertical glances at the parameter
    values (x, y[, phi]): glance.start_pose's, in float32 as the MJX build computes them."""
    z_start, z_limit = vertical_span(objects, p)
    x, y = (np.asarray(v, np.float32) for v in values[:2])
    lift = p.skin + p.pad_half_thickness
    pos = np.stack([x, y, np.full_like(x, np.float32(z_start + lift))], -1)
    quat = np.zeros((x.size, 4), np.float32)
    quat[:, 0] = 1.0
    if len(values) == 3:
        phi = np.asarray(values[2], np.float32)
        quat[:, 0], quat[:, 3] = np.cos(phi / 2), np.sin(phi / 2)
    return pos, quat, np.array([0.0, 0.0, -1.0]), float(np.float32(z_start - z_limit))


class warnings_to_stderr:
    """MuJoCo's warnings (a full contact buffer, C's auto-reset) as one stderr line each, while in
    this block: its default handler prints them to stdout, where `hapticjax build-table --json` writes
    its one JSON line, and appends them to MUJOCO_LOG.TXT in the working directory."""

    def __enter__(self):
        self._previous = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(lambda msg: print(f"hapticjax: MuJoCo warning: {msg}", file=sys.stderr,
                                                      flush=True))
        return self

    def __exit__(self, *exc):
        mujoco.set_mju_user_warning(self._previous)
        return False


def _run_block(objects: ObjectSet, k: int, values: list[np.ndarray], p: SimParams):
    with warnings_to_stderr():
        return _glances(objects, k, values, p)


def _glances(objects: ObjectSet, k: int, values: list[np.ndarray], p: SimParams):
    m, pad = object_model(objects, k, p)
    d = mujoco.MjData(m)
    pos, quat, inward, travel = start_poses(objects, values, p)
    n = num_steps(objects, p)
    out = [glance(m, d, pad, pos[i].astype(np.float64), quat[i].astype(np.float64), inward, travel, n, p)
           for i in range(pos.shape[0])]
    return (np.stack([o[0] for o in out]), np.stack([o[1] for o in out]),
            np.array([o[2] for o in out]), np.array([o[3] for o in out]))


CGROUP_ROOT = Path("/sys/fs/cgroup")      # the cgroup v2 hierarchy (in a container: its own)
PROC_CGROUP = Path("/proc/self/cgroup")    # where in it this process is ("0::/PATH")


def cgroup_cpus(cpu_max: str) -> int | None:
    """The cores a cgroup v2 CPU quota allows ("QUOTA PERIOD" in cpu.max, rounded up), None without one
    ("max PERIOD")."""
    quota, _, period = cpu_max.strip().partition(" ")
    try:
        return max(1, math.ceil(int(quota) / int(period or 100000)))
    except (ValueError, ZeroDivisionError):   # "max": no quota
        return None


def cgroup_quota(root: Path | None = None, proc: Path | None = None) -> int | None:
    """The tightest cgroup v2 CPU quota over this process's cgroup and its ancestors (a quota set on a
    parent, e.g. a systemd slice, binds every cgroup below it), in cores; None without one. `root`,
    `proc`: CGROUP_ROOT, PROC_CGROUP."""
    root, proc, rel = root or CGROUP_ROOT, proc or PROC_CGROUP, "/"
    try:
        rel = next((line[3:] for line in proc.read_text().splitlines() if line.startswith("0::")), "/")
    except OSError:
        pass
    d, quotas = root / rel.strip().lstrip("/"), []
    while True:
        try:
            q = cgroup_cpus((d / "cpu.max").read_text())
        except OSError:
            q = None
        if q:
            quotas.append(q)
        if d == root or root not in d.parents:
            break
        d = d.parent
    return min(quotas) if quotas else None


def workers() -> int:
    """One worker process per core this process may run on: its affinity mask, bounded by a cgroup's CPU
    quota (a container's --cpus shows every core of the host in the mask)."""
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    quota = cgroup_quota()
    return min(n, quota) if quota else n


def run_glances(objects: ObjectSet, grid, p: SimParams, *, progress: Callable[[int], None] | None = None,
                processes: int | None = None) -> dict[str, np.ndarray]:
    """Every object x every grid cell in C MuJoCo: glance.run_glances' arrays (pressure
    [K, *cells, T, T], pose [K, *cells, 7], reason and steps [K, *cells]). `processes`: worker
    processes (default one per core; 1 runs in this process). The workers are `python -m
    hapticjax.world.c_glance` subprocesses fed blocks of glances through pipes, not multiprocessing's:
    its spawned workers re-import the caller's main script, which breaks a script without a
    `__main__` guard, and a fork would copy JAX's threads mid-flight."""
    g = glance_grid(objects, grid, p)
    axes = g.axes()
    cells = [v.ravel() for v in np.meshgrid(*(np.arange(c) for c in g.cells), indexing="ij")]
    values = [ax[i] for ax, i in zip(axes, cells)]
    size = cells[0].size
    tasks = [(k, lo, min(lo + BLOCK, size)) for k in range(objects.num_objects) for lo in range(0, size, BLOCK)]
    K, T = objects.num_objects, p.taxels
    pressure, pose = np.zeros((K, size, T, T), np.float32), np.zeros((K, size, 7), np.float32)
    reason, steps = np.zeros((K, size), np.int32), np.zeros((K, size), np.int32)
    lock = threading.Lock()

    def store(task, res):
        k, lo, hi = task
        pressure[k, lo:hi], pose[k, lo:hi], reason[k, lo:hi], steps[k, lo:hi] = res
        if progress:
            with lock:
                progress(hi - lo)

    block = lambda task: (task[0], [v[task[1]:task[2]] for v in values])
    processes = min(workers() if processes is None else processes, len(tasks))
    if processes <= 1:
        for task in tasks:
            store(task, _run_block(objects, *block(task), p))
    else:
        _run_in_workers(objects, p, tasks, block, store, processes)
    shape = (K,) + tuple(g.cells)
    return {"pressure": pressure.reshape(shape + (T, T)), "pose": pose.reshape(shape + (7,)),
            "reason": reason.reshape(shape), "steps": steps.reshape(shape)}


def _run_in_workers(objects, p, tasks, block, store, processes: int) -> None:
    """Feed `tasks` to `processes` worker subprocesses, one block at a time each, `store` every result.
    The first error (a worker's exception, a worker that died, an interrupt of this process) stops the
    feeding, kills every worker and is raised here."""
    todo = list(reversed(tasks))
    lock = threading.Lock()
    errors: list[BaseException] = []
    procs: list[subprocess.Popen] = []
    root = str(Path(__file__).resolve().parent.parent.parent)   # so the worker imports this hapticjax
    # JAX_PLATFORMS=cpu: a worker needs no accelerator, and on a GPU machine each would otherwise claim
    # most of the GPU's memory should anything in it start JAX's GPU backend
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])),
               JAX_PLATFORMS="cpu")

    def serve():
        try:
            with lock:
                if errors:
                    return
                # -P: the working directory does not go first on sys.path (another checkout there
                # would shadow this hapticjax)
                proc = subprocess.Popen([sys.executable, "-P", "-m", "hapticjax.world.c_glance"],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
                procs.append(proc)
            pickle.dump((objects, p), proc.stdin)
            while not errors:
                with lock:
                    if not todo:
                        break
                    task = todo.pop()
                pickle.dump(block(task), proc.stdin)
                proc.stdin.flush()
                try:
                    reply = pickle.load(proc.stdout)
                except EOFError:
                    raise RuntimeError(f"a C MuJoCo worker process exited with code {proc.wait()} "
                                       "(its error is printed above)") from None
                if "error" in reply:
                    raise reply["error"]
                store(task, reply["result"])
            pickle.dump(None, proc.stdin)
            proc.stdin.close()
            if proc.wait() != 0 and not errors:
                raise RuntimeError(f"a C MuJoCo worker process exited with code {proc.returncode}")
        except BaseException as e:   # noqa: BLE001 (re-raised in the caller's thread below)
            errors.append(e)

    threads = [threading.Thread(target=serve, daemon=True) for _ in range(processes)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    except BaseException as e:   # an interrupt of this process: stop the feeding, then clean up below
        errors.insert(0, e)
    finally:
        with lock:
            if errors:
                for proc in procs:
                    proc.kill()
        for proc in procs:
            proc.wait()
            for f in (proc.stdin, proc.stdout):
                if f and not f.closed:
                    try:
                        f.close()
                    except OSError:
                        pass
    if errors:
        raise errors[0]


def _worker() -> None:
    """A worker subprocess: (objects, params), then blocks (k, values) until None; a reply per block,
    {"result": arrays} or {"error": the exception, its traceback as a note, which the caller raises}.
    The pipe is a private copy of stdout and fd 1 goes to stderr (whatever C code prints there cannot
    corrupt the replies); an interrupt is the caller's to handle (it kills the workers)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    inp = sys.stdin.buffer
    objects, p = pickle.load(inp)
    while (task := pickle.load(inp)) is not None:
        try:
            reply = {"result": _run_block(objects, *task, p)}
        except Exception as e:  # noqa: BLE001 - handed to the caller, which raises it
            e.add_note("in a C MuJoCo worker process:\n" + traceback.format_exc())
            try:
                reply = {"error": pickle.loads(pickle.dumps(e))}
            except Exception:  # noqa: BLE001 - an exception that does not pickle: its text
                reply = {"error": RuntimeError(f"{type(e).__name__}: {e}\n{traceback.format_exc()}")}
        pickle.dump(reply, out)
        out.flush()
        if "error" in reply:
            return


if __name__ == "__main__":
    _worker()
