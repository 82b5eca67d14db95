"""Pictures of the world, rendered with MuJoCo's own renderer: every object with its socket indices,
and the tactile atlas (the pressure image at every socket centre of every object).

Mesh sets (YCB, a JSON file of meshes) draw each object's original mesh (visual only; the physics
collides its convex pieces, which a third panel shows, each in its own colour) and take their atlas
from the set's glance table on a coarse grid (`hapticjax render --objects ycb --grid 5`): one
pressure panel per (object, cell), laid out as the cells lie over the area.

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


def render_object(objects: ObjectSet, k: int, params: SimParams = SimParams(), size=(480, 640),
                  pieces: bool = False):
    """(RGB image, socket label pixel positions) of object k with the pad parked above it. A mesh object
    shows its original mesh, or with `pieces` its convex pieces (scene.view_scene_spec)."""
    import mujoco  # noqa: PLC0415

    from hapticjax.world.scene import view_scene_spec  # noqa: PLC0415

    model = view_scene_spec(objects, k, params, pieces=pieces).compile()
    data = mujoco.MjData(model)
    if objects.kind == "composite":
        data.qpos[:3] = (0.0, 0.0, 0.16)
        cam = _camera((0.0, -0.01, 0.0), 0.62, 90.0, -55.0)
        labels = [(s, (x, y, 0.055)) for s, (x, y) in enumerate(SOCKETS)]
    elif objects.kind == "mesh":
        # framed on the object: its height and footprint from the set's entry
        entry = objects.meshes[k]
        data.qpos[:3] = (10.0, 10.0, 1.0)              # the pad out of view
        cam = _camera((0.0, 0.0, entry.height / 2), 0.34, 60.0, -35.0)
        labels = []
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
                    pixels: int = 480, pieces: bool = False) -> np.ndarray:
    """RGB image [pixels, pixels, 3] of object k seen straight from above through an orthographic camera,
    spanning exactly [-half_extent, half_extent]^2 in world x (right) and y (up, image row 0 at +y), so
    glance positions in metres plot onto it linearly. The pad is parked out of view. A mesh object shows
    its original mesh (or with `pieces` its convex pieces: scene.view_scene_spec)."""
    import mujoco  # noqa: PLC0415

    from hapticjax.world.scene import view_scene_spec  # noqa: PLC0415

    spec = view_scene_spec(objects, k, params, pieces=pieces)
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
    if objects.kind == "mesh":
        return write_mesh_pictures(objects, out, params)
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


# ------------------------------------------------------------------------------------- mesh sets

MESH_GRID = 5          # the default atlas grid of a mesh set (cells 7.5 cm apart over +-15 cm)


def top_view_extent(params: SimParams = SimParams()) -> float:
    """Half width (m) of a mesh set's top view: the exploration area plus the pad's reach beyond its edge."""
    return params.extent + params.half_width


def _plt():
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    return plt


def _draw_area(ax, params: SimParams, cells: np.ndarray | None = None):
    """The exploration area (dashed), the pad's 8 cm footprint at the centre (for scale) and grid cells."""
    plt = _plt()
    e, h = params.extent, params.half_width
    ax.add_patch(plt.Rectangle((-e, -e), 2 * e, 2 * e, fill=False, ec="white", ls="--", lw=0.8))
    ax.add_patch(plt.Rectangle((-h, -h), 2 * h, 2 * h, fill=False, ec="tab:cyan", lw=0.8))
    if cells is not None:
        xx, yy = np.meshgrid(cells, cells, indexing="ij")
        ax.plot(xx.ravel(), yy.ravel(), "+", color="tab:cyan", ms=5, mew=0.8)


def _mesh_caption(objects: ObjectSet, k: int) -> str:
    from hapticjax.world.mesh_sets import mesh_objects  # noqa: PLC0415

    obj = mesh_objects(objects)[k]
    w = obj.extent * 100
    return f"{obj.name}: {w[0]:.1f} x {w[1]:.1f} x {w[2]:.1f} cm, {len(obj.faces)} triangles, {len(obj.pieces)} convex pieces"


def write_mesh_pictures(objects: ObjectSet, out: Path, params: SimParams = SimParams()) -> list[Path]:
    """Per object: its top view over the area (the original mesh), a perspective view of the original mesh
    and one of its convex pieces; and the set's sheet of top views."""
    plt = _plt()
    out.mkdir(parents=True, exist_ok=True)
    e = top_view_extent(params)
    paths, tops = [], []
    for k, name in enumerate(objects.object_names):
        top = render_top_view(objects, k, e, params, pixels=400)
        mesh_img, _ = render_object(objects, k, params, size=(360, 480))
        piece_img, _ = render_object(objects, k, params, size=(360, 480), pieces=True)
        fig, axes = plt.subplots(1, 3, figsize=(13.5, 4.3), dpi=100, gridspec_kw=dict(width_ratios=[1, 1.33, 1.33]))
        axes[0].imshow(top, extent=(-e, e, -e, e))
        _draw_area(axes[0], params)
        axes[0].set_title("top view over the area: original mesh\n(dashed: exploration area; cyan: the 8 cm pad)",
                          fontsize=8)
        axes[0].tick_params(labelsize=7); axes[0].set_xlabel("world x (m)", fontsize=8)
        axes[0].set_ylabel("world y (m)", fontsize=8)
        axes[1].imshow(mesh_img); axes[1].set_axis_off()
        axes[1].set_title("the original mesh (drawn; MuJoCo renders it, the physics does not use it)", fontsize=8)
        axes[2].imshow(piece_img); axes[2].set_axis_off()
        axes[2].set_title("the convex pieces the physics collides (CoACD, one colour each)", fontsize=8)
        fig.suptitle(_mesh_caption(objects, k), fontsize=10)
        fig.tight_layout()
        path = out / f"object_{k:02d}_{name}.png"
        fig.savefig(path); plt.close(fig)
        paths.append(path); tops.append(top)
    cols = min(4, len(tops))
    rows = int(np.ceil(len(tops) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 3.5 * rows + 0.4), dpi=100, squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for k, (ax, top) in enumerate(zip(axes.ravel(), tops)):
        ax.imshow(top, extent=(-e, e, -e, e))
        _draw_area(ax, params)
        ax.set_title(f"{k}: {objects.object_names[k]}", fontsize=9)
    fig.suptitle(f"{objects.name}: top views over the exploration area (MuJoCo render of the original meshes; "
                 "the physics collides their convex pieces)\ndashed: the +-15 cm area; cyan: the 8 cm pad at "
                 "the centre", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.45 / (3.5 * rows + 0.4)))
    path = out / f"{objects.name}_objects.png"
    fig.savefig(path); plt.close(fig)
    return [path] + paths


def atlas_cells(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, str]:
    """(pressure [K, G, G, T, T], pose [K, G, G, 7], note) of a mesh table on x, y; a table with further
    glance axes (a rotation) is shown at the middle index of each (the note says so)."""
    pressure, pose, note = np.asarray(arrays["pressure"]), np.asarray(arrays["pose"]), ""
    extra = pressure.ndim - 5
    for _ in range(extra):
        mid = pressure.shape[3] // 2
        pressure, pose = pressure[:, :, :, mid], pose[:, :, :, mid]
    if extra:
        note = "; further glance axes at their middle cell"
    return pressure, pose, note


def mesh_atlas_figure(objects: ObjectSet, arrays: dict[str, np.ndarray], grid: int, params: SimParams = SimParams()):
    """The tactile atlas of a mesh set as a matplotlib figure: per object its top view (original mesh, the
    grid cells marked) beside a grid x grid block of pressure panels, one per cell, placed as the cells lie
    (x right, y up), each with the skin's final height (cm). Pressure and pose come from the glance table."""
    plt = _plt()
    pressure, pose, note = atlas_cells(arrays)
    K, G = pressure.shape[0], pressure.shape[1]
    if G != grid:
        raise ValueError(f"atlas: the table has {G} cells per axis, expected {grid}")
    e = top_view_extent(params)
    cells = np.linspace(-params.extent, params.extent, G)
    lift = params.skin + params.pad_half_thickness
    per_row = 1 if K == 1 else 2
    rows = int(np.ceil(K / per_row))
    cell_in = 0.72
    w_block = 2 * G * cell_in + 0.4
    head_in = 0.8   # the two-line title, anchored 0.1 inch below the top edge whatever the figure's height
    fig = plt.figure(figsize=(per_row * w_block + 0.2, rows * (G * cell_in + 0.45) + head_in), dpi=100)
    outer = fig.add_gridspec(rows, per_row, left=0.02, right=0.98, bottom=0.01, top=1 - head_in / fig.get_figheight(),
                             wspace=0.08, hspace=0.22)
    for k in range(K):
        block = outer[k // per_row, k % per_row].subgridspec(G, 2 * G, wspace=0.05, hspace=0.05)
        ax = fig.add_subplot(block[:, :G])
        ax.imshow(render_top_view(objects, k, e, params, pixels=320), extent=(-e, e, -e, e))
        _draw_area(ax, params, cells)
        ax.set_xticks([]); ax.set_yticks([])
        ax.set_title(f"{k}: {objects.object_names[k]}", fontsize=8, loc="left")
        for i in range(G):              # x index: column
            for j in range(G):          # y index: row, +y at the top
                axp = fig.add_subplot(block[G - 1 - j, G + i])
                # image rows = taxel i (pad x), columns = taxel j (pad y): show x right, y up
                axp.imshow(pressure[k, i, j].T, origin="lower", vmin=0, vmax=1, cmap="inferno",
                           interpolation="nearest")
                axp.set_xticks([]); axp.set_yticks([])
                axp.text(0.03, 0.97, f"{(pose[k, i, j, 2] - lift) * 100:.1f}", transform=axp.transAxes,
                         ha="left", va="top", fontsize=5, color="white")
    step = 2 * params.extent / (G - 1) * 100
    fig.suptitle(f"tactile atlas: {objects.name}, grid {G} (cells {step:.1f} cm apart over +-{params.extent * 100:.0f} cm"
                 f"{note}), from the glance table\nleft: top view of the original mesh (MuJoCo render; the physics "
                 "collides its convex pieces), cyan +: the cells; right: the pressure (0..1) of the glance at each "
                 "cell, placed as the cells lie (x right, y up), the number the skin's final height (cm)", fontsize=8,
                 y=1 - 0.1 / fig.get_figheight(), va="top")
    return fig


def write_mesh_atlas(objects: ObjectSet, out: Path, grid: int, params: SimParams = SimParams(),
                     arrays: dict[str, np.ndarray] | None = None, progress: bool = False) -> Path:
    """The mesh set's tactile atlas from its glance table (loaded from the cache, or built: MJX)."""
    plt = _plt()
    if arrays is None:
        from hapticjax.table import load_or_build_arrays  # noqa: PLC0415

        arrays, _, _ = load_or_build_arrays(objects, grid, params, progress=progress)
    fig = mesh_atlas_figure(objects, arrays, grid, params)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{objects.name}_tactile_atlas.png"
    fig.savefig(path); plt.close(fig)
    return path


def render_all(objects: ObjectSet, out: Path, params: SimParams = SimParams(), grid: int | None = None,
               progress: bool = False) -> list[Path]:
    """Every picture of the set; `grid` is a mesh set's atlas grid (default MESH_GRID)."""
    out = Path(out)
    if objects.kind == "mesh":
        pictures = write_object_pictures(objects, out, params)
        return pictures + [write_mesh_atlas(objects, out, grid or MESH_GRID, params, progress=progress)]
    return write_object_pictures(objects, out, params) + [write_atlas(objects, out, params)]
