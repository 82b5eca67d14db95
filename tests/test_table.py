"""The glance table: determinism, the content-addressed cache, lookup rounding, bad input."""

import dataclasses
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import cli_in_process

from hapticjax import table
from hapticjax.world.objects import composite_set
from hapticjax.world.params import SimParams

OBJ = composite_set()


def test_building_twice_gives_the_same_table_on_cpu(tmp_path):
    a = table.build_arrays(OBJ, 2, progress=False)
    b = table.build_arrays(OBJ, 2, progress=False)
    for name in ("pressure", "pose", "reason", "steps"):
        np.testing.assert_array_equal(a[name], b[name])


def test_cache_key_changes_with_every_content_input(tmp_path):
    base = table.cache_key(OBJ, 7, SimParams())
    assert table.cache_key(OBJ, 7, SimParams()) == base
    assert table.cache_key(OBJ, 9, SimParams()) != base
    for field, value in [("threshold", 9.0), ("skin", 0.004), ("timestep", 0.002), ("speed", 0.05)]:
        assert table.cache_key(OBJ, 7, dataclasses.replace(SimParams(), **{field: value})) != base, field
    other = dataclasses.replace(OBJ, features=OBJ.features[:-1] + ((0, 0, 0, 0),))
    assert table.cache_key(other, 7, SimParams()) != base


def test_cache_hit_then_corrupt_or_stale_file_is_rebuilt(tmp_path, capsys):
    arrays, path, built = table.load_or_build_arrays(OBJ, 2, progress=False, directory=tmp_path)
    assert built and path.exists()
    again, path2, built2 = table.load_or_build_arrays(OBJ, 2, progress=False, directory=tmp_path)
    assert path2 == path and not built2
    np.testing.assert_array_equal(again["pressure"], arrays["pressure"])
    # corrupt: flip bytes in the middle of the file
    raw = bytearray(path.read_bytes())
    mid = len(raw) // 2
    raw[mid: mid + 64] = bytes(b ^ 0xFF for b in raw[mid: mid + 64])
    path.write_bytes(bytes(raw))
    rebuilt, _, built3 = table.load_or_build_arrays(OBJ, 2, progress=False, directory=tmp_path)
    assert built3 and "stale or corrupt" in capsys.readouterr().err
    np.testing.assert_array_equal(rebuilt["pressure"], arrays["pressure"])
    # stale: a valid npz under this name whose recorded key is another's
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    meta = json.loads(str(data["meta"])); meta["key"] = "0" * 20
    data["meta"] = np.array(json.dumps(meta))
    table.write_npz_atomic(path, data)
    _, _, built4 = table.load_or_build_arrays(OBJ, 2, progress=False, directory=tmp_path)
    assert built4
    assert not list(tmp_path.glob("*.tmp"))  # atomic writes leave no temporaries


def _toy(grid):
    K = 2
    p = jnp.arange(K * grid * grid * 256, dtype=jnp.float32).reshape(K, grid, grid, 16, 16)
    pose = jnp.arange(K * grid * grid * 7, dtype=jnp.float32).reshape(K, grid, grid, 7)
    return table.GlanceTable(p, pose, jnp.array([-0.15, -0.15]), jnp.array([0.15, 0.15]))


@pytest.mark.parametrize("grid", [61, 7, 6])
def test_lookup_rounding_at_corners_and_centre(grid):
    t = _toy(grid)
    g1 = grid - 1
    cases = {(-1.0, -1.0): (0, 0), (1.0, 1.0): (g1, g1), (-1.0, 1.0): (0, g1), (1.0, -1.0): (g1, 0),
             (-5.0, 7.0): (0, g1),  # clipped into the box
             (0.0, 0.0): (g1 // 2, g1 // 2) if grid % 2 else (grid // 2, grid // 2)}  # even: ties go up
    for a, idx in cases.items():
        np.testing.assert_array_equal(table.grid_index(t, jnp.array(a)), idx)
        pressure, pose = table.lookup(t, 1, jnp.array(a))
        np.testing.assert_array_equal(pressure, t.pressure[1, idx[0], idx[1]])
        np.testing.assert_array_equal(pose, t.pose[1, idx[0], idx[1]])
    # half a cell off a cell centre still rounds to that cell; every cell centre maps to itself
    centres = table.action_of_index(t, jnp.stack(jnp.meshgrid(jnp.arange(grid), jnp.arange(grid)), -1))
    np.testing.assert_array_equal(jax.vmap(jax.vmap(lambda a: table.grid_index(t, a)))(centres),
                                  jnp.stack(jnp.meshgrid(jnp.arange(grid), jnp.arange(grid)), -1))
    eps = 0.49 * 2.0 / g1
    np.testing.assert_array_equal(table.grid_index(t, jnp.array([-1.0 + eps, 1.0 - eps])), (0, g1))


def test_lookup_jits_and_vmaps():
    t = _toy(7)
    f = jax.jit(jax.vmap(table.lookup, in_axes=(None, 0, 0)))
    k = jnp.array([0, 1, 1]); a = jnp.array([[-1.0, -1.0], [0.0, 0.0], [1.0, 1.0]])
    p, pose = f(t, k, a)
    assert p.shape == (3, 16, 16) and pose.shape == (3, 7)
    np.testing.assert_array_equal(pose[2], t.pose[1, 6, 6])


def _cli(*args, env=None):
    """`hapticjax ARGS` in a fresh process: the CLI's own device setup (one XLA host device per core)."""
    import os
    e = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "hapticjax.cli", *args], capture_output=True, text=True, env=e,
                          timeout=600)


def _cli_here(*args, env=None):
    """`hapticjax ARGS` in this process (conftest.cli_in_process): no process start."""
    return cli_in_process(*args, env=env, timeout=600)


@pytest.mark.parametrize("args,needle", [
    (["build-table", "--objects", "spheres"], "unknown object set"),
    (["build-table", "--grid", "1"], "grid must be >= 2"),
    (["build-table", "--grid", "x"], "grid must be an integer"),
])
def test_build_table_bad_input_exits_2_with_one_line(tmp_path, args, needle):
    r = _cli_here(*args, "--cache", str(tmp_path / "c"))
    assert r.returncode == 2
    assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "c").exists()


def test_unwritable_cache_dir_exits_2_and_writes_nothing(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    r = _cli_here("build-table", "--grid", "3", env={"HAPTICJAX_CACHE": str(blocker / "sub")})
    assert r.returncode == 2 and "not writable" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    bad = tmp_path / "objects.json"
    bad.write_text('[{"name": "a", "features": [0, 1, 2]}]')
    r = _cli_here("build-table", "--objects", str(bad), "--cache", str(tmp_path / "c"))
    assert r.returncode == 2 and "entry 0 (a)" in r.stderr
    assert not (tmp_path / "c").exists()


def test_build_table_cli_caches_and_exports(tmp_path):
    out = tmp_path / "t.npz"
    r = _cli_here("build-table", "--grid", "2", "--quiet", "--cache", str(tmp_path / "c"), "--export", str(out))
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["built"] is True and info["pressure"] == [13, 2, 2, 16, 16]
    with np.load(out) as z:
        assert z["pressure"].shape == (13, 2, 2, 16, 16) and z["pose"].shape == (13, 2, 2, 7)
        np.testing.assert_allclose(z["axis_x"], [-0.15, 0.15])
        assert list(z["object_names"][:2]) == ["object0", "object1"]
        assert z["features"].tolist()[0] == [2, 2, 3, 0]
    r = _cli_here("build-table", "--grid", "2", "--quiet", "--cache", str(tmp_path / "c"))
    assert json.loads(r.stdout)["built"] is False


def test_bench_table_prints_json():
    r = _cli("bench-table", "--grid", "2", "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["rollouts"] == 13 * 2 * 2 and out["rollouts_per_s"] > 0 and out["backend"] == "cpu"
    assert out["total_s_compile_included"] >= out["build_s"] > 0


def test_bench_table_without_grid_times_the_default_grid():
    """`hapticjax bench-table` with no --grid passed grid=None on to the build and crashed; it times
    the default grid-61 table, as `hapticjax bench` does."""
    from hapticjax.cli import build_parser

    assert build_parser().parse_args(["bench-table"]).grid == 61
    assert build_parser().parse_args(["bench-table", "--grid", "5,5,2"]).grid == (5, 5, 2)


def test_the_runs_build_replaces_an_older_file_of_its_key(composite_g7, tmp_path_factory, monkeypatch, tmp_path):
    """conftest.fresh_build copies the run's build into the hapticjax cache, and replaces a file of the
    same key left there before (another build, other flags): the tests and the commands they start
    then read the same table (real_table is the run's build; a CLI loads the cache's file)."""
    from conftest import fresh_build

    monkeypatch.setenv("HAPTICJAX_CACHE", str(tmp_path))
    arrays, path, _, _ = fresh_build(tmp_path_factory, "composite-g7", OBJ, 7)   # built already: loaded
    shared = table.cache_dir() / path.name
    assert shared.parent == tmp_path and shared.read_bytes() == path.read_bytes()
    stale = dict(arrays, pressure=arrays["pressure"] * 0.5)
    np.savez(shared, **stale)
    fresh_build(tmp_path_factory, "composite-g7", OBJ, 7)
    assert shared.read_bytes() == path.read_bytes()
    assert not list(tmp_path.glob("*.tmp*"))
