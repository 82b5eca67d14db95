"""Where the glance-table build's time goes, and what each change to the rollout buys (docs/performance.md,
"Table build").

Times one batch of glances at random cells of a grid (every object of the set, a fixed seed) through
each rollout variant, compile apart (the first call compiles; the best of `--repeats` later calls is
reported, as wall time and as the process's CPU time, the steadier figure on a shared machine):

  reference          the reference rollout: a fixed-length lax.scan of num_steps steps from the start
  reference-no-rays  the same with the taxel rays replaced by a constant (physics alone; the glances then
                     never stop on contact, which does not change what a scan step costs)
  while              a lax.while_loop from the start that ends when every glance of the batch has stopped
  while+skip         the while loop, each glance started where its free descent can first
                     come within reach of the object (glance.free_descent, glance._skip_steps)
  while+skip-no-rays the same with the rays replaced by a constant (its physics alone)
  while+skip+compact the composite set's default (hapticjax/world/compact.py): the same glances, the loop
                     over the batch, the rays cast only for the glances that have left their straight
                     descent or sit at the threshold (composite only; skipped for other sets)

`--build` times whole table builds instead (glance.run_glances after a warm-up build, so compile
apart): reference, while, while+skip with the chunks in grid order, while+skip with the chunks in the
order of the skipped steps, and the default build (the composite set: the same with the compact rollout; a mesh set:
the reference scan, glance.uses_reference; the other rows run the fast rollout on a mesh set too, since 2026-12-20).

The batch mode counts the lane-steps: the steps each glance needs (its `steps`), the steps it skips, and the steps
the batch runs (num_steps for the scan, the slowest glance's for the while loop, for every lane).

  python experiments/table_speed.py --objects composite --grid 61 --batch 1024 [--json out.json]
  python experiments/table_speed.py --objects ycb:007_tuna_fish_can,013_apple --grid 31,31,9 --batch 128
  python experiments/table_speed.py --objects composite --grid 13 --build
  python experiments/table_speed.py --objects composite --grid 61 --lane-steps ~/.cache/hapticjax/table-composite-g61-*.npz

`--lane-steps TABLE.npz` counts, without timing anything, the lane-steps per glance each rollout runs over
a whole built table (its `steps`, and `glance.skipped_steps` for its cells), in chunks of `--batch`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count() or 1}")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from hapticjax import compile_cache  # noqa: E402
from hapticjax.world import glance  # noqa: E402
from hapticjax.world.objects import load_object_set  # noqa: E402
from hapticjax.world.params import SimParams  # noqa: E402

VARIANTS = {   # name: (make_rollout keywords, rays replaced)
    "reference": (dict(reference=True), False),
    "reference-no-rays": (dict(reference=True), True),
    "while": (dict(skip=False), False),
    "while+skip": (dict(), False),
    "while+skip-no-rays": (dict(), True),
    "while+skip+compact": (dict(compact=True), False),
}


@contextlib.contextmanager
def no_rays(p: SimParams):
    """Taxel rays replaced by a constant: no contact is ever sensed (physics cost alone)."""
    saved = glance.pressure_image, glance.taxel_distances
    glance.pressure_image = lambda m, d, pad, p_: jnp.zeros((p.taxels, p.taxels), d.qpos.dtype)
    glance.taxel_distances = lambda m, d, pad, p_, pos=None, rot=None: -jnp.ones(p.taxels ** 2, d.qpos.dtype)
    try:
        yield
    finally:
        glance.pressure_image, glance.taxel_distances = saved


def time_variant(sub, p, args, kw, rays_off, repeats):
    ctx = no_rays(p) if rays_off else contextlib.nullcontext()
    with ctx:
        fn = glance.batched_rollout.__wrapped__(sub, p, len(args) - 1, **kw)   # fresh, not lru-cached
        t = time.perf_counter()
        out = jax.device_get(fn(*args))
        first = time.perf_counter() - t
        best = cpu = np.inf
        for _ in range(repeats):
            t, c = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn(*args))
            best, cpu = min(best, time.perf_counter() - t), min(cpu, time.process_time() - c)
    return first, best, cpu, out


# reference=False is explicit: a mesh set's default build is the reference one (glance.uses_reference)
BUILDS = {"reference": dict(reference=True), "while": dict(skip=False, reference=False),
          "while+skip, grid order": dict(sort=False, compact=False, reference=False),
          "while+skip, sorted": dict(compact=False, reference=False),
          "default (composite: while+skip+compact, sorted; mesh: the reference)": dict()}


def time_builds(objects, grid, p, repeats):
    rows, ref = [], None
    for name, kw in BUILDS.items():
        glance.batched_rollout.cache_clear()
        glance.run_glances(objects, grid, p, **kw)       # compile (or load) every program
        best = cpu = np.inf
        for _ in range(repeats):
            t, c = time.perf_counter(), time.process_time()
            out = glance.run_glances(objects, grid, p, **kw)
            best, cpu = min(best, time.perf_counter() - t), min(cpu, time.process_time() - c)
        ref = out if ref is None else ref
        same = all(np.array_equal(out[k], ref[k]) for k in out)
        glances = int(out["reason"].size)
        rows.append({"variant": name, "glances": glances, "build_s": round(best, 2), "build_cpu_s": round(cpu, 2),
                     "glances_per_s": round(glances / best, 1), "equal_to_reference": same})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def lane_steps(objects, grid, p, path: Path, chunk: int) -> dict:
    steps = np.load(path)["steps"].astype(np.int64)
    g = glance.glance_grid(objects, grid, p)
    if steps.shape[1:] != tuple(g.cells):
        raise SystemExit(f"{path}: cells {steps.shape[1:]}, not the grid's {tuple(g.cells)}")
    idx = [v.ravel() for v in np.meshgrid(*(np.arange(n) for n in steps.shape), indexing="ij")]
    axes = g.axes()
    skipped = np.concatenate([glance.skipped_steps(sub, p, idx[0][sel] - ks[0], *[ax[i[sel]] for ax, i in zip(axes, idx[1:])])
                              for sub, ks in glance.programs(objects)
                              for sel in [np.isin(idx[0], ks)]])
    s = steps.ravel()
    run = s - skipped

    def per_chunk(x, order):
        x = x[order]
        return round(float(np.mean([x[a:a + chunk].max() for a in range(0, x.size, chunk)])), 1)

    grid_order = np.arange(s.size)
    return {"num_steps": glance.num_steps(objects, p), "glances": int(s.size), "chunk": chunk,
            "mean_steps_needed": round(float(s.mean()), 2), "mean_steps_skipped": round(float(skipped.mean()), 2),
            "while_grid_order": per_chunk(s, grid_order), "while_skip_grid_order": per_chunk(run, grid_order),
            "while_skip_sorted": per_chunk(run, np.argsort(skipped, kind="stable")),
            "lower_bound_mean_run": round(float(run.mean()), 2),
            "reasons": np.bincount(np.load(path)["reason"].ravel(), minlength=4).tolist()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", default="composite")
    ap.add_argument("--grid", default="61")
    ap.add_argument("--batch", type=int, default=1024, help="glances per object program")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--build", action="store_true", help="time whole builds (run_glances) per variant")
    ap.add_argument("--lane-steps", type=Path, metavar="TABLE.npz", help="count lane-steps over a built table")
    a = ap.parse_args(argv)
    compile_cache.enable()
    objects, p = load_object_set(a.objects), SimParams()
    grid = tuple(int(v) for v in a.grid.split(",")) if "," in a.grid else int(a.grid)
    meta = {"objects": a.objects, "grid": a.grid, "devices": jax.local_device_count(),
            "backend": jax.default_backend(), "jax": jax.__version__,
            "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count()}
    if a.lane_steps:
        print(json.dumps({**meta, **lane_steps(objects, grid, p, a.lane_steps, a.batch)}))
        return
    if a.build:
        rows = time_builds(objects, grid, p, a.repeats)
        if a.json:
            a.json.write_text(json.dumps({**meta, "rows": rows}, indent=1))
        return
    g = glance.glance_grid(objects, grid, p)
    axes = g.axes()
    rng = np.random.default_rng(a.seed)
    n = glance.num_steps(objects, p)
    ndev = jax.local_device_count()
    batch = -(-a.batch // ndev) * ndev
    rows = []
    for sub, ks in glance.programs(objects):
        k = rng.integers(0, ks.size, batch).astype(np.int32)
        params = [ax[rng.integers(0, ax.size, batch)] for ax in axes]
        skipped = glance.skipped_steps(sub, p, k, *params)
        for name in a.variants.split(","):
            kw, rays_off = VARIANTS[name]
            if kw.get("compact") and not glance.uses_compact(sub):
                continue
            first, best, cpu, out = time_variant(sub, p, [k, *params], kw, rays_off, a.repeats)
            steps = np.asarray(out[3]).astype(np.int64)
            loop = name.startswith("while")
            ran = (steps - (skipped if "skip" in name else 0)).max() if loop else n
            rows.append({
                "program": sub.name, "variant": name, "glances": batch,
                "compile_and_first_s": round(first, 2), "call_s": round(best, 3), "call_cpu_s": round(cpu, 3),
                "glances_per_s": round(batch / best, 1),
                "steps_per_lane_run": int(ran), "num_steps": n,
                "mean_steps_needed": round(float(steps.mean()), 2),
                "mean_steps_skipped": round(float(skipped.mean()), 2) if "skip" in name else 0.0,
                "reasons": np.bincount(np.asarray(out[2]), minlength=4).tolist(),
            })
            print(json.dumps(rows[-1]), flush=True)
    report = {**meta, "batch": batch, "rows": rows}
    if a.json:
        a.json.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
