"""`hapticjax render` writes real MuJoCo renders and the tactile atlas. It needs offscreen GL (OSMesa or
EGL): where none works the render test is skipped with the render command's own reason, unless
HAPTICJAX_REQUIRE_RENDER=1 (set by .ci/run, which installs libosmesa6) makes that a failure."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REQUIRE = "HAPTICJAX_REQUIRE_RENDER"


@pytest.fixture(scope="module")
def offscreen_gl():
    """Skip (or fail, with HAPTICJAX_REQUIRE_RENDER=1) unless a renderer can be made the way the render
    command makes one, in a fresh process with this environment (the GL backend is chosen at import)."""
    r = subprocess.run([sys.executable, "-c", "from hapticjax.render import gl_problem; print(gl_problem() or '')"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    problem = r.stdout.strip()
    if problem:
        if os.environ.get(REQUIRE) == "1":
            pytest.fail(f"{REQUIRE}=1 but {problem}")
        pytest.skip(problem)


def test_render_composite_writes_objects_and_atlas(tmp_path, offscreen_gl):
    r = subprocess.run([sys.executable, "-m", "hapticjax.cli", "render", "--objects", "composite",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    import matplotlib.image as mpimg
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert "composite_objects.png" in names and "composite_tactile_atlas.png" in names
    assert len([n for n in names if n.startswith("object_")]) == 13
    for name in ("composite_objects.png", "object_01_object1.png", "composite_tactile_atlas.png"):
        img = mpimg.imread(tmp_path / name)
        assert img.shape[0] > 200 and img.shape[1] > 200
        assert img[..., :3].std() > 0.05, f"{name} looks blank"


def test_render_bad_out_exits_2(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("x")
    r = subprocess.run([sys.executable, "-m", "hapticjax.cli", "render", "--out", str(f)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "not a directory" in r.stderr


@pytest.mark.parametrize("require, outcome", [(None, "1 skipped"), ("1", "1 error")])
def test_without_gl_the_render_test_skips_unless_required(require, outcome):
    # MUJOCO_GL=disable: mujoco loads no GL backend at all, as on a machine with neither OSMesa nor EGL
    env = {k: v for k, v in os.environ.items() if k != REQUIRE}
    env.update(MUJOCO_GL="disable", **({REQUIRE: require} if require else {}))
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rsf", "-p", "no:cacheprovider",
                        f"{Path(__file__)}::test_render_composite_writes_objects_and_atlas"],
                       capture_output=True, text=True, timeout=600, env=env, cwd=ROOT)
    out = r.stdout + r.stderr
    assert outcome in out, out[-3000:]
    assert "offscreen rendering failed" in out and "libosmesa6" in out, out[-3000:]   # render's own reason
    assert r.returncode == (0 if require is None else 1), out[-3000:]


def test_a_tall_mesh_atlas_keeps_its_title_clear_of_the_first_row(monkeypatch):
    """The mesh atlas of a 12-object set is ~25 inches tall: its two-line title must stay above the first
    row's object names (it was placed at 98 % of the height, i.e. 0.5 inch down, and covered them). No
    GL needed: the top views are replaced by a grey image."""
    from types import SimpleNamespace

    import numpy as np

    from hapticjax import render

    monkeypatch.setattr(render, "render_top_view", lambda *a, **k: np.full((8, 8, 3), 128, np.uint8))
    K, G = 12, 5
    objects = SimpleNamespace(name="ycb", object_names=[f"{k:03d}_object" for k in range(K)])
    arrays = dict(pressure=np.zeros((K, G, G, 16, 16), np.float32), pose=np.zeros((K, G, G, 7), np.float32))
    fig = render.mesh_atlas_figure(objects, arrays, G)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    title = fig._suptitle.get_window_extent(renderer)
    names = [ax._left_title.get_window_extent(renderer) for ax in fig.axes if ax.get_title(loc="left")]
    assert len(names) == K
    assert title.y0 > max(n.y1 for n in names), (title, max(n.y1 for n in names))
    assert title.y1 <= fig.bbox.y1          # and on the figure
