"""conftest.release_compiled_programs, which every test module runs at its end: a worker that kept the
whole suite's compiled programs reached the kernel's memory-map limit and LLVM aborted it (CI at
8e8730e). The maps those programs hold come back, and hapticjax's own program caches are emptied."""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import pytest

from conftest import memory_maps, release_compiled_programs


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="counts /proc/self/maps")
def test_released_programs_give_their_memory_maps_back():
    from hapticjax import run

    release_compiled_programs()
    start = memory_maps()
    kept = [jax.jit(lambda x, i=i: jnp.sin(x * i) @ jnp.cos(x.T + i) + jnp.cumsum(x, 0)) for i in range(30)]
    for f in kept:
        f(jnp.ones((8, 8))).block_until_ready()
    run._PROGRAMS["probe"] = kept
    before = float(kept[3](jnp.ones((8, 8)))[0, 0])
    grown = memory_maps() - start
    assert grown > 100, grown                   # ~11 maps a program on XLA:CPU
    release_compiled_programs()
    assert not run._PROGRAMS
    assert memory_maps() - start < 0.3 * grown, (start, grown, memory_maps())
    assert float(kept[3](jnp.ones((8, 8)))[0, 0]) == pytest.approx(before)   # recompiled, same result
