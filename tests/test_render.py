"""`hapticjax render` writes real MuJoCo renders and the tactile atlas (needs offscreen GL: OSMesa)."""

import subprocess
import sys



def test_render_composite_writes_objects_and_atlas(tmp_path):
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
