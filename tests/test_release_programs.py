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


def test_the_compile_log_says_where_a_tests_time_went(tmp_path):
    """HAPTICJAX_TEST_COMPILE_LOG=FILE: one JSON line per test with its wall time and its process's
    tracing, lowering and compile seconds; nested traces (a jit inside a jit) counted once."""
    import json
    import os
    import subprocess
    from pathlib import Path

    import conftest
    (tmp_path / "test_probe.py").write_text(
        "import jax, jax.numpy as jnp\n"
        "def test_compiles():\n"
        "    inner = jax.jit(lambda x: jnp.sin(x) * 2)\n"
        "    jax.jit(lambda x: inner(x) + jnp.cumsum(x))(jnp.ones(64)).block_until_ready()\n"
        "def test_nothing():\n"
        "    pass\n")
    (tmp_path / "conftest.py").write_text(Path(conftest.__file__).read_text())
    (tmp_path / "unit_scheduling.py").write_text((Path(conftest.__file__).parent / "unit_scheduling.py").read_text())
    log = tmp_path / "log.jsonl"
    env = dict(os.environ, HAPTICJAX_TEST_COMPILE_LOG=str(log), JAX_COMPILATION_CACHE_DIR=str(tmp_path / "xla"))
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:xdist", "-p", "no:cacheprovider",
                        str(tmp_path / "test_probe.py")], capture_output=True, text=True, env=env, cwd=tmp_path,
                       timeout=300)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    rows = {r["test"].split("::")[-1]: r for r in map(json.loads, log.read_text().splitlines())}
    assert set(rows) == {"test_compiles", "test_nothing"}
    busy, idle = rows["test_compiles"], rows["test_nothing"]
    assert busy["trace"] > 0 and busy["compile"] > 0 and busy.get("lower", -1) >= 0
    assert busy["trace"] + busy["lower"] + busy["compile"] <= busy["wall"] + 1e-3
    assert idle.get("trace", 0.0) + idle.get("compile", 0.0) < 0.1 * busy["compile"] and idle["wall"] >= 0


def test_nested_spans_count_once():
    from conftest import _union
    assert _union([(0.0, 4.0), (1.0, 2.0), (3.0, 5.0), (7.0, 8.0)]) == pytest.approx(6.0)
    assert _union([]) == 0.0
