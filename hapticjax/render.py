"""Pictures of the world, rendered with MuJoCo's own renderer: every object with its socket indices,
and the tactile atlas (the pressure image at every socket centre of every object).

Offscreen GL: on a machine without a display MuJoCo needs OSMesa (Debian: `apt-get install libosmesa6`)
or EGL; MUJOCO_GL picks one (we default to osmesa when no display is set).
"""

from __future__ import annotations

import os

# MuJoCo picks its GL backend when it is first imported: choose before anything imports it.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "osmesa"

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from hapticjax.world.objects import FEATURE_NAMES, SOCKETS, ObjectSet
from hapticjax.world.params import SimParams

GL_HINT = ("offscreen rendering failed ({err}); install OSMesa (Debian/Ubuntu: apt-get install libosmesa6) "
           "and set MUJOCO_GL=osmesa, or install EGL (libegl1 libgl1-mesa-dri) and set MUJOCO_GL=egl")


class RenderError(RuntimeError):
    pass


def _renderer(model, height, width):
    import mujoco  # noqa: PLC0415

    try:
        return mujoco.Renderer(model, height, width)
    except Exception as e:  # noqa: BLE001 - the GL backends raise many kinds
        raise RenderError(GL_HINT.format(err=f"{type(e).__name__}: {e}".strip())) from None


def gl_problem() -> str | None:
    """Why offscreen rendering fails here (the message `hapticjax render` would stop with), or None when
    a MuJoCo renderer can be made with the GL backend MUJOCO_GL picks. The backend is fixed when mujoco
    is first imported, so ask in a fresh process to learn what the render command will meet."""
    import mujoco  # noqa: PLC0415

    try:
        _renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()
    except RenderError as e:
        return str(e)
    return None


def _camera(lookat, distance, azimuth, elevation):
    import mujoco  # noqa: PLC0415

    cam = mujoco.MjvCamera()
    cam.lookat[:] = lookat
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    return cam


def _project(points, cam, fovy_deg, height, width):
    """Pixel coordinates of world points seen by a MuJoCo free camera (for labels)."""
    az, el = np.radians(cam.azimuth), np.radians(cam.elevation)
    fwd = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    eye = np.asarray(cam.lookat) - cam.distance * fwd
    right = np.cross(fwd, [0.0, 0.0, 1.0]); right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    f = 0.5 * height / np.tan(np.radians(fovy_deg) / 2)
    rel = np.asarray(points) - eye
    depth = rel @ fwd
    return np.stack([width / 2 + f * (rel @ right) / depth, height / 2 - f * (rel @ up) / depth], -1)


def render_object(objects: ObjectSet, k: int, params: SimParams = SimParams(), size=(480, 640)):
    """(RGB image, socket label pixel positions) of object k with the pad parked above it."""
    import mujoco  # noqa: PLC0415

    from hapticjax.world.scene import object_scene_spec  # noqa: PLC0415

    model = object_scene_spec(objects, k, params).compile()
    data = mujoco.MjData(model)
    if objects.kind == "composite":
        data.qpos[:3] = (0.0, 0.0, 0.16)
        cam = _camera((0.0, -0.01, 0.0), 0.62, 90.0, -55.0)
        labels = [(s, (x, y, 0.055)) for s, (x, y) in enumerate(SOCKETS)]
    else:
        data.qpos[:3] = (0.0, 0.0, 0.2)
        cam = _camera((0.0, 0.0, 0.07), 0.35, 90.0, -30.0)
        labels = []
    mujoco.mj_forward(model, data)
    r = _renderer(model, *size)
    try:
        r.update_scene(data, camera=cam)
        img = r.render().copy()
    finally:
        r.close()
    px = _project([p for _, p in labels], cam, model.vis.global_.fovy, *size) if labels else np.zeros((0, 2))
    return img, [(s, tuple(p)) for (s, _), p in zip(labels, px)]


def render_top_view(objects: ObjectSet, k: int, half_extent: float, params: SimParams = SimParams(),
                    pixels: int = 480) -> np.ndarray:
    """RGB image [pixels, pixels, 3] of object k seen straight from above through an orthographic camera,
    spanning exactly [-half_extent, half_extent]^2 in world x (right) and y (up, image row 0 at +y), so
    glance positions in metres plot onto it linearly. The pad is parked out of view."""
    import mujoco  # noqa: PLC0415

    from hapticjax.world.scene import object_scene_spec  # noqa: PLC0415

    spec = object_scene_spec(objects, k, params)
    spec.visual.global_.orthographic = 1
    spec.visual.global_.fovy = 2.0 * half_extent      # orthographic: the vertical extent in metres
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[:3] = (10.0, 10.0, 1.0)                  # the pad far off to the side
    mujoco.mj_forward(model, data)
    r = _renderer(model, pixels, pixels)
    try:
        r.update_scene(data, camera=_camera((0.0, 0.0, 0.0), 1.0, 90.0, -90.0))
        return r.render().copy()
    finally:
        r.close()


def write_object_pictures(objects: ObjectSet, out: Path, params: SimParams = SimParams()) -> list[Path]:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    out.mkdir(parents=True, exist_ok=True)
    paths, thumbs = [], []
    for k, name in enumerate(objects.object_names):
        img, labels = render_object(objects, k, params)
        title = name
        if objects.kind == "composite":
            title += "  " + str(tuple(objects.features[k]))
        fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=100)
        ax.imshow(img); ax.set_axis_off(); ax.set_title(title)
        for s, (x, y) in labels:
            f = objects.features[k][s]
            ax.text(x, y, f"socket {s}\n{f}: {FEATURE_NAMES[f]}", color="white", ha="center", va="bottom",
                    fontsize=9, bbox=dict(facecolor="black", alpha=0.55, pad=2, edgecolor="none"))
        path = out / f"object_{k:02d}_{name}.png"
        fig.savefig(path, bbox_inches="tight"); plt.close(fig)
        paths.append(path); thumbs.append((title, img, labels))
    cols = 4 if len(thumbs) > 4 else len(thumbs)
    rows = int(np.ceil(len(thumbs) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), dpi=100, squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, (title, img, labels) in zip(axes.ravel(), thumbs):
        ax.imshow(img); ax.set_title(title, fontsize=9)
        for s, (x, y) in labels:
            ax.text(x, y, str(s), color="white", ha="center", fontsize=8,
                    bbox=dict(facecolor="black", alpha=0.6, pad=1, edgecolor="none"))
    fig.tight_layout()
    path = out / f"{objects.name}_objects.png"
    fig.savefig(path); plt.close(fig)
    return [path] + paths


def atlas_glances(objects: ObjectSet, params: SimParams = SimParams()) -> dict[str, np.ndarray]:
    """MJX glances at every socket centre of every object (composite) or at x = 0 for five tilts (HAM)."""
    from hapticjax.world.glance import run_glance_points  # noqa: PLC0415

    K = objects.num_objects
    if objects.kind == "composite":
        k = np.repeat(np.arange(K), len(SOCKETS))
        a0 = np.tile([x for x, _ in SOCKETS], K)
        a1 = np.tile([y for _, y in SOCKETS], K)
        cols = len(SOCKETS)
    else:
        phis = np.radians(np.linspace(-params.ham_phi_deg, params.ham_phi_deg, 5))
        k = np.repeat(np.arange(K), len(phis)); a0 = np.zeros(k.size); a1 = np.tile(phis, K)
        cols = len(phis)
    res = run_glance_points(objects, k, a0, a1, params)
    return {name: v.reshape((K, cols) + v.shape[1:]) for name, v in res.items()}


def write_atlas(objects: ObjectSet, out: Path, params: SimParams = SimParams()) -> Path:
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    g = atlas_glances(objects, params)
    K, C = g["pressure"].shape[:2]
    fig, axes = plt.subplots(K, C, figsize=(1.5 * C + 1.8, 1.5 * K), dpi=100, squeeze=False)
    for k in range(K):
        for c in range(C):
            ax = axes[k, c]
            # image rows = taxel i (pad x), columns = taxel j (pad y); show x right, y up
            ax.imshow(g["pressure"][k, c].T, origin="lower", vmin=0, vmax=1, cmap="inferno")
            ax.set_xticks([]); ax.set_yticks([])
            if objects.kind == "composite":
                f = objects.features[k][c]
                ax.set_title(f"s{c}: {FEATURE_NAMES[f]}  z={g['pose'][k, c, 2] * 100:.1f}cm", fontsize=7)
            else:
                phi = np.linspace(-params.ham_phi_deg, params.ham_phi_deg, C)[c]
                ax.set_title(f"phi={phi:.0f}", fontsize=7)
            if c == 0:
                ax.set_ylabel(objects.object_names[k], fontsize=7)
    fig.suptitle(f"tactile atlas: {objects.name} (pressure 0..1, final pad height)", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{objects.name}_tactile_atlas.png"
    fig.savefig(path); plt.close(fig)
    return path


def render_all(objects: ObjectSet, out: Path, params: SimParams = SimParams()) -> list[Path]:
    return write_object_pictures(objects, Path(out), params) + [write_atlas(objects, Path(out), params)]
