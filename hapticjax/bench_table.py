"""Throughput of the glance-table build: all objects x grid cells through MJX, compile included."""

from __future__ import annotations

import platform
import time

import jax
import numpy as np

from hapticjax.world.glance import make_batched, run_glances
from hapticjax.world.objects import ObjectSet
from hapticjax.world.params import SimParams


def bench(objects: ObjectSet, grid: int = 61, *, chunk: int | None = None,
          params: SimParams = SimParams()) -> dict:
    """Build the whole table once, timing compile (first chunk) apart from the steady state."""
    if chunk is None:
        chunk = 1024 if jax.default_backend() == "cpu" else 16384
    total = objects.num_objects * grid * grid
    ndev = jax.device_count()
    chunk = -(-min(chunk, total) // ndev) * ndev
    make_batched.cache_clear()
    fn = make_batched(objects, params)
    k = np.zeros(chunk, np.int32); a = np.zeros(chunk)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(k, a, a))  # compile + one chunk
    first = time.perf_counter() - t0
    t1 = time.perf_counter()
    run_glances(objects, grid, params, chunk=chunk)
    build = time.perf_counter() - t1
    dev = jax.devices()[0]
    return {
        "objects": objects.name, "grid": grid, "rollouts": total, "chunk": chunk,
        "backend": jax.default_backend(), "device": getattr(dev, "device_kind", str(dev)), "devices": ndev,
        "cpu": platform.processor() or platform.machine(), "jax": jax.__version__,
        "compile_and_first_chunk_s": round(first, 3),
        "build_s": round(build, 3),
        "total_s_compile_included": round(first + build, 3),
        "rollouts_per_s": round(total / build, 1),
    }
