"""Throughput of the glance-table build: all objects x grid cells through MJX, compile included."""

from __future__ import annotations

import platform
import time

import jax
import numpy as np

from hapticjax.world.glance import batched_rollout, grid_cells, make_batched, program_chunk, programs, run_glances
from hapticjax.world.objects import ObjectSet
from hapticjax.world.params import SimParams


def bench(objects: ObjectSet, grid=61, *, chunk: int | None = None,
          params: SimParams = SimParams(), per_object: bool | None = None) -> dict:
    """Build the whole table once, timing compile (first chunk of every program) apart from the steady
    state. `per_object` picks a mesh set's programs (glance.programs; False: one pool of every piece)."""
    if chunk is None:
        chunk = 1024 if jax.default_backend() == "cpu" else 16384
    cells = grid_cells(objects, grid, params)
    per = int(np.prod(cells))
    total = objects.num_objects * per
    ndev = jax.device_count()
    batched_rollout.cache_clear()
    progs = programs(objects, per_object)
    t0 = time.perf_counter()
    for sub, ks in progs:   # compile + one chunk, at the batch size the build runs
        n = program_chunk(ks.size * per, chunk)
        k = np.zeros(n, np.int32); a = np.zeros(n)
        jax.block_until_ready(make_batched(sub, params, len(cells))(k, *(a,) * len(cells)))
    first = time.perf_counter() - t0
    t1 = time.perf_counter()
    run_glances(objects, grid, params, chunk=chunk, per_object=per_object)
    build = time.perf_counter() - t1
    dev = jax.devices()[0]
    return {
        "objects": objects.name, "grid": grid, "rollouts": total,
        "chunk": program_chunk(progs[0][1].size * per, chunk),
        "programs": len(progs),
        "backend": jax.default_backend(), "device": getattr(dev, "device_kind", str(dev)), "devices": ndev,
        "cpu": platform.processor() or platform.machine(), "jax": jax.__version__,
        "compile_and_first_chunk_s": round(first, 3),
        "build_s": round(build, 3),
        "total_s_compile_included": round(first + build, 3),
        "rollouts_per_s": round(total / build, 1),
    }
