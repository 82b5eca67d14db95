"""Episode pictures: a trained run's deterministic policy replayed on one object, glance by glance.

`replay_episodes(load_run(run_dir))` runs the very rollout the run's final evaluation runs
(`train.rollout`, deterministic, every object, the same evaluation key), with `record=True` so the
trajectory also keeps what each step saw and thought: the pressure image and final pad pose of every
glance, the classifier's probabilities over the K objects and the STOP probability at every decision
point. An episode is therefore one of the episodes counted in eval.json (with pose noise or an object
offset: the first of the object's evaluation episodes), not a re-enactment beside it. Where the env
moved the object (its random cell shift, on for mesh sets, or its offset) the top view draws it where
that episode put it (`Episode.object_shift`), and the title gives the displacement.

Pictures (matplotlib, Agg):
  draw_episode     the object's top view with the numbered glances (world x, y in metres, the pad's 8 cm
                   footprint, the exploration area), each glance's 16 x 16 pressure image, the
                   classifier's probabilities after each glance (true class green, the argmax outlined)
                   and the STOP (decision point, predicted label, right or wrong)
  write_gif        the same figure revealed one glance per frame, then the STOP frame
  draw_sheet       a contact sheet: one compact row per object

The top view is a MuJoCo render (render.render_top_view, orthographic, so metres map linearly onto it; a
mesh object is drawn as its original mesh, the physics colliding its convex pieces);
where offscreen GL is unavailable it falls back to a schematic drawn from the scene's geometry (each
object geom's footprint, shaded by its height) and the figure title says so.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import textwrap
from pathlib import Path

from hapticjax import render  # first: it picks MuJoCo's GL backend before anything imports mujoco

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from hapticjax import env as env_lib  # noqa: E402
from hapticjax.config import Config  # noqa: E402
from hapticjax.run import FINAL_EVAL_INDEX, RunDirError, SavedRun, open_run, restore_run_state  # noqa: E402
from hapticjax.table import GlanceTable, TableError, load_or_build_table  # noqa: E402
from hapticjax.train import epoch_key, make_train, rollout, split_run_key  # noqa: E402
from hapticjax.world.objects import FEATURE_NAMES, SOCKETS, ObjectSet, load_object_set  # noqa: E402
from hapticjax.world.params import SimParams  # noqa: E402

PARAMS = ("best", "last")       # the best epoch's parameters (eval.json's headline) or the last epoch's
DPI = 100
# Episode figure (inches): the top view, then one column per glance (pressure above, probabilities below).
TOP_W, COL_W, FIG_H = 4.4, 2.1, 5.0
# Contact sheet (inches): per row the top view, the pressure images, the probability heat map, a summary.
SHEET_TOP_W, SHEET_COL_W, SHEET_HEAT_COL_W, SHEET_HEAT_PAD, SHEET_TEXT_W = 1.5, 1.0, 0.32, 0.7, 2.0
SHEET_ROW_H, SHEET_TITLE_H, SHEET_MIN_W = 1.45, 0.95, 7.0
GIF_FPS = 1.0


class ReplayError(ValueError):
    """A run directory, object or seed that cannot be replayed; the message says why (CLI: exit 2)."""


# --------------------------------------------------------------------------------------- the run


@dataclasses.dataclass(frozen=True)
class LoadedRun:
    run_dir: Path
    config: Config
    table: GlanceTable
    objects: ObjectSet
    model: object
    params: object            # one seed's parameters
    seed_index: int
    which: str                # "best" or "last"
    epoch: int                # the epoch these parameters are from (0: after pre-training)
    checkpoint_epoch: int     # epochs done at the checkpoint read


def read_config(run_dir: str | Path) -> Config:
    """The run's Config; ReplayError if `run_dir` is not a run directory or holds no checkpoint."""
    return _open(run_dir).config


def _open(run_dir: str | Path) -> SavedRun:
    try:
        return open_run(run_dir)
    except RunDirError as e:
        raise ReplayError(f"--run {e}") from None


def check_indices(config: Config, object_index: int | None, seed_index: int) -> ObjectSet:
    """The run's object set; ReplayError for an object or seed index out of range."""
    objects = load_object_set(config.env.objects)
    k = objects.num_objects
    if object_index is not None and not 0 <= object_index < k:
        raise ReplayError(f"--object {object_index}: out of range, the run's object set "
                          f"{objects.name!r} has {k} objects (0..{k - 1})")
    if not 0 <= seed_index < config.seeds:
        raise ReplayError(f"--seed-index {seed_index}: out of range, the run trained {config.seeds} "
                          f"seed{'s' if config.seeds > 1 else ''} (0..{config.seeds - 1})")
    return objects


def _seed_keys(config: Config, seed_index: int):
    """(init, train, eval) keys of one seed, as run_training derives them."""
    return split_run_key(jax.random.PRNGKey(config.seed + seed_index))


def load_run(run_dir: str | Path, seed_index: int = 0, which: str = "best", table: GlanceTable | None = None,
             progress: bool = False) -> LoadedRun:
    """One seed's trained parameters from the run's latest checkpoint: the best epoch's (`which="best"`,
    what eval.json's top level reports) or the last epoch's. `table` skips loading the run's table."""
    if which not in PARAMS:
        raise ReplayError(f"--params {which!r}: use {' or '.join(PARAMS)}")
    run_dir = Path(run_dir)
    run = _open(run_dir)
    config = run.config
    objects = check_indices(config, None, seed_index)
    if table is None:
        try:
            table = load_or_build_table(config.env.objects, config.env.grid, progress=progress)
        except TableError as e:
            raise ReplayError(str(e)) from None
    trainer = make_train(config, table)
    try:
        state = restore_run_state(run, table)
    except RunDirError as e:
        raise ReplayError(str(e)) from None
    step = run.epoch
    if which == "best":
        params, epoch = state.best_params, int(np.asarray(state.best_epoch)[seed_index])
    else:
        params, epoch = state.train.params, int(step)
    params = jax.tree.map(lambda x: x[seed_index], params)
    return LoadedRun(run_dir=run_dir, config=config, table=table, objects=objects, model=trainer.model,
                     params=params, seed_index=seed_index, which=which, epoch=epoch, checkpoint_epoch=int(step))


# ------------------------------------------------------------------------------------ episodes


@dataclasses.dataclass(frozen=True)
class Episode:
    """One deterministic episode, host arrays. N glances; decision point t has t glances taken."""

    object_index: int
    object_name: str
    pressure: np.ndarray      # [N, T, T] pressure image of glance i + 1
    pose: np.ndarray          # [N, 7] final pad pose of glance i + 1 (world frame: position m, quat w x y z)
    glance: np.ndarray        # [N, d] the commanded glance in physical units (clipped to the area)
    probs: np.ndarray         # [N + 1, K] classifier probabilities at decision point t
    p_stop: np.ndarray        # [N + 1] the policy's STOP probability at decision point t
    forced: np.ndarray        # [N + 1] the decision at t was forced (min_glances, N_max)
    label: int                # the class predicted at the STOP (decision point N)
    correct: bool
    reward: float
    object_shift: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2))
    # [2] (world x, y, m) where the episode moved the object from its place in the table: the env's
    # random cell shift times the cell pitch plus its continuous offset (0 where both are off)

    @property
    def n_glances(self) -> int:
        return int(self.pressure.shape[0])


def _rollout_fn(config: Config, model, episodes: int):
    horizon = config.env.horizon

    def run(params, key, table, objects):
        env_params = env_lib.make_params(config.env, jnp.float32(config.env.b))
        return rollout(model, params, key, env_params, table, episodes, horizon, deterministic=True,
                       object_index=objects, record=True)
    return jax.jit(run)


def replay_episodes(run: LoadedRun) -> list[Episode]:
    """The deterministic episode of every object, from the final evaluation's rollout (module doc)."""
    config, table = run.config, run.table
    k = table.num_objects
    noisy = config.env.noisy
    repeats = config.train.final_eval_episodes if noisy else 1
    objects = jnp.repeat(jnp.arange(k, dtype=jnp.int32), repeats)
    k_eval = _seed_keys(config, run.seed_index)[2]
    k_det, _ = jax.random.split(epoch_key(k_eval, FINAL_EVAL_INDEX))   # evaluate()'s deterministic key
    traj = jax.device_get(_rollout_fn(config, run.model, k * repeats)(run.params, k_det, table, objects))
    lo, hi = np.asarray(table.lo, float), np.asarray(table.hi, float)
    out = []
    for obj in range(k):
        b = obj * repeats
        live, stopped = np.asarray(traj.live[:, b]), np.asarray(traj.stopped[:, b])
        n = int(np.sum(live & ~stopped))
        if not (stopped[n] and live[n]):
            raise RuntimeError(f"replay: the episode of object {obj} did not stop at decision point {n}")
        rec = {name: np.asarray(v[:, b]) for name, v in traj.record.items()}
        logits = rec["cls_logits"][: n + 1].astype(np.float64)
        probs = np.exp(logits - logits.max(-1, keepdims=True))
        probs /= probs.sum(-1, keepdims=True)
        dl = rec["decision_logits"][: n + 1].astype(np.float64)
        p_stop = 1.0 / (1.0 + np.exp(dl[:, env_lib.GLANCE] - dl[:, env_lib.STOP]))
        glance = lo + (np.clip(np.asarray(traj.glance[:n, b], float), -1, 1) + 1) / 2 * (hi - lo)
        moved = object_shift(table, rec["shift"][0], rec["offset"][0])
        out.append(Episode(object_index=obj, object_name=table.object_names[obj], pressure=rec["pressure"][:n],
                           pose=rec["pose"][:n], glance=glance, probs=probs, p_stop=p_stop,
                           forced=np.asarray(traj.forced[: n + 1, b]), label=int(np.argmax(logits[n])),
                           correct=bool(traj.correct[n, b]),
                           reward=float(np.sum(np.asarray(traj.reward[:, b]) * live)), object_shift=moved))
    return out


def object_shift(table: GlanceTable, shift, offset) -> np.ndarray:
    """[2] world (x, y) displacement (m) of an episode's object: its cell shift [d] times the cell pitch
    plus its offset [d], on the table's x and y axes (env.glance_observation moves it so)."""
    cells = np.asarray(table.cells, float)
    steps = np.asarray([c if table.is_periodic(i) else c - 1 for i, c in enumerate(cells)], float)
    pitch = (np.asarray(table.hi, float) - np.asarray(table.lo, float)) / np.maximum(steps, 1)
    moved = np.asarray(offset, float) + np.asarray(shift, float) * pitch
    out = np.zeros(2)
    for i, name in enumerate(table.param_names):
        if name in ("x", "y"):
            out[("x", "y").index(name)] = moved[i]
    return out


# ------------------------------------------------------------------------------------ top view


@dataclasses.dataclass(frozen=True)
class TopView:
    half_extent: float
    image: np.ndarray | None          # the MuJoCo render, or None: draw `shapes`
    shapes: tuple = ()                # schematic: ((polygon [n, 2], top z m), ...)
    note: str = ""                    # why the view is schematic ("" for a render)

    @property
    def schematic(self) -> bool:
        return self.image is None


def view_half_extent(objects: ObjectSet, sim: SimParams = SimParams()) -> float:
    """Half width (m) of the top view: the exploration area plus the pad's reach beyond its edge (composite
    and mesh sets, whose glances cover the same area), or the primitive and a pad tilted by up to 90
    degrees (HAM)."""
    return sim.extent + sim.half_width if objects.kind in ("composite", "mesh") else 0.1


def _circle(c, r, n=48):
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)], -1)


def schematic_shapes(objects: ObjectSet, k: int, sim: SimParams = SimParams()) -> tuple:
    """Footprints of object k's geoms seen from above, from the compiled MuJoCo scene (no GL needed):
    ((convex polygon [n, 2] in world x, y, top height z), ...), lowest first. A sphere sunk into the base
    plate (the dome) shows its rim at z = 0."""
    import mujoco  # noqa: PLC0415
    from scipy.spatial import ConvexHull  # noqa: PLC0415

    from hapticjax.world.scene import object_scene_spec  # noqa: PLC0415

    model = object_scene_spec(objects, k, sim).compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    feature = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, "feature")
    box, sphere, capsule, cylinder, mesh = (int(t) for t in (
        mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
        mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_MESH))
    shapes = []
    for g in range(model.ngeom):
        if model.geom_matid[g] != feature:
            continue
        typ, size = int(model.geom_type[g]), model.geom_size[g]
        pos, rot = data.geom_xpos[g].copy(), data.geom_xmat[g].reshape(3, 3)
        if typ == box:
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * size
            pts3 = pos + corners @ rot.T
            pts, top = pts3[:, :2], pts3[:, 2].max()
        elif typ == sphere:
            r = size[0]
            rim = np.sqrt(max(r * r - pos[2] ** 2, 0.0)) if pos[2] < 0 else r
            pts, top = _circle(pos, rim), pos[2] + r
        elif typ in (capsule, cylinder):
            r, ends = size[0], [pos + s * size[1] * rot[:, 2] for s in (-1, 1)]
            pts = np.concatenate([_circle(e, r) for e in ends])
            top = max(e[2] for e in ends) + (r if typ == capsule else 0.0)
        elif typ == mesh:
            m = model.geom_dataid[g]
            v = model.mesh_vert[model.mesh_vertadr[m]: model.mesh_vertadr[m] + model.mesh_vertnum[m]]
            pts3 = pos + v @ rot.T
            pts, top = pts3[:, :2], pts3[:, 2].max()
        else:
            pts, top = _circle(pos, model.geom_rbound[g]), pos[2] + model.geom_rbound[g]
        hull = ConvexHull(pts)
        shapes.append((pts[hull.vertices], float(top)))
    return tuple(sorted(shapes, key=lambda s: s[1]))


class TopViews:
    """Top views of an object set, rendered once per object; after the first GL failure every further one
    is schematic without trying again (`schematic=True`: always schematic)."""

    def __init__(self, objects: ObjectSet, pixels: int = 480, schematic: bool = False,
                 sim: SimParams = SimParams()):
        self.objects, self.pixels, self.sim = objects, pixels, sim
        self.half = view_half_extent(objects, sim)
        self.failure = "schematic view requested" if schematic else None
        self.detail = ""          # the GL error, with render.GL_HINT's advice
        self._cache: dict[int, TopView] = {}

    def __call__(self, k: int) -> TopView:
        if k not in self._cache:
            image = None
            if self.failure is None:
                try:
                    image = render.render_top_view(self.objects, k, self.half, self.sim, self.pixels)
                except render.RenderError as e:
                    self.failure = "offscreen GL unavailable"
                    self.detail = str(e)
            self._cache[k] = (TopView(self.half, image) if image is not None else
                              TopView(self.half, None, schematic_shapes(self.objects, k, self.sim),
                                      self.failure))
        return self._cache[k]


def _quat_matrix(q):
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def pad_footprint(pose, sim: SimParams = SimParams()) -> np.ndarray:
    """[4, 2] world x, y corners of the pad's sensing face at a final pose (tilted pads project narrower)."""
    h = sim.half_width
    corners = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    return (np.asarray(pose[:3], float) + corners @ _quat_matrix(pose[3:]).T)[:, :2]


# ------------------------------------------------------------------------------------- drawing


def _plt():
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    return plt


def figure_size(n_glances: int) -> tuple[float, float]:
    """Inches of an episode figure (and of every GIF frame) with `n_glances` glances; pixels are DPI x this."""
    return TOP_W + COL_W * max(n_glances, 1), FIG_H


def sheet_size(num_objects: int, max_glances: int) -> tuple[float, float]:
    """Inches of the contact sheet: one row per object, columns for the longest episode."""
    m = max(max_glances, 1)
    w = SHEET_TOP_W + SHEET_COL_W * m + SHEET_HEAT_PAD + SHEET_HEAT_COL_W * m
    return w + max(SHEET_TEXT_W, SHEET_MIN_W - w), SHEET_TITLE_H + SHEET_ROW_H * num_objects


def pixel_size(inches: tuple[float, float]) -> tuple[int, int]:
    """(width, height) in pixels of a figure of `inches` saved at DPI."""
    return round(inches[0] * DPI), round(inches[1] * DPI)


def _verdict(ep: Episode) -> str:
    return "right" if ep.correct else "wrong"


def _verdict_color(ep: Episode) -> str:
    return "tab:green" if ep.correct else "tab:red"


def _draw_top(ax, view: TopView, ep: Episode, table: GlanceTable, objects: ObjectSet, shown: int, stop: bool,
              compact: bool = False):
    plt = _plt()
    e = view.half_extent
    dx, dy = (float(v) for v in ep.object_shift)   # the object where this episode put it
    if view.schematic:
        ax.set_facecolor("0.9")
        tops = [t for _, t in view.shapes] or [1.0]
        cmap, hi = plt.get_cmap("YlOrBr"), max(max(tops), 1e-3)
        for poly, top in view.shapes:
            ax.add_patch(plt.Polygon(np.asarray(poly) + [dx, dy], closed=True, fc=cmap(0.25 + 0.7 * top / hi),
                                     ec="0.25", lw=0.6))
        if not compact:
            ax.text(0.01, 0.01, "schematic: darker = taller", transform=ax.transAxes, fontsize=6, color="0.3")
    else:
        ax.set_facecolor("0.8")
        ax.imshow(view.image, extent=(-e + dx, e + dx, -e + dy, e + dy), interpolation="bilinear")
    if objects.kind == "composite" and not compact:
        for s, (x, y) in enumerate(SOCKETS):
            ax.text(x + dx, y + dy - 0.062, f"s{s} {FEATURE_NAMES[objects.features[ep.object_index][s]]}", ha="center",
                    va="top", fontsize=7, color="white", bbox=dict(fc="black", alpha=0.45, pad=1, ec="none"))
    if tuple(table.param_names) == ("x", "y"):
        lo, hi = np.asarray(table.lo, float), np.asarray(table.hi, float)
        ax.add_patch(plt.Rectangle(lo, *(hi - lo), fill=False, ec="white", ls="--", lw=0.8))
    xy = ep.pose[:shown, :2]
    for i in range(shown):
        last = i == shown - 1
        ax.add_patch(plt.Polygon(pad_footprint(ep.pose[i]), closed=True, fc="tab:cyan" if last else "none",
                                 alpha=0.25 if last else 0.9, ec="tab:cyan", lw=0.8))
    if shown > 1:
        ax.plot(xy[:, 0], xy[:, 1], "-", color="tab:cyan", lw=1.0, alpha=0.9)
    for i, (x, y) in enumerate(xy):
        ax.text(x, y, str(i + 1), ha="center", va="center", fontsize=6 if compact else 9, color="black",
                fontweight="bold", bbox=dict(boxstyle="circle,pad=0.2", fc="white", ec="tab:cyan", lw=1.2))
    if stop and shown:
        x, y = xy[-1]
        ax.plot([x], [y], marker="o", ms=16 if compact else 26, mfc="none", mec=_verdict_color(ep), mew=2.0)
        if not compact:
            name = table.object_names[ep.label]
            ax.text(0.5, 0.985, f"STOP after glance {shown}: {name} ({_verdict(ep)})", transform=ax.transAxes,
                    ha="center", va="top", fontsize=9, color="white", fontweight="bold",
                    bbox=dict(fc=_verdict_color(ep), alpha=0.85, ec="none", pad=2))
    ax.set_xlim(-e, e)
    ax.set_ylim(-e, e)
    ax.set_aspect("equal")
    if compact:
        ax.set_xticks([]); ax.set_yticks([])
    else:
        ticks = [t for t in (-0.15, -0.1, 0.0, 0.1, 0.15) if abs(t) <= e]
        ax.set_xticks(ticks); ax.set_yticks(ticks)
        ax.tick_params(labelsize=7)
        ax.set_xlabel("world x (m)", fontsize=8)
        ax.set_ylabel("world y (m)", fontsize=8)


def _glance_title(ep: Episode, i: int, table: GlanceTable) -> str:
    names = tuple(table.param_names)
    if names == ("x", "y"):
        x, y, z = ep.pose[i, :3] * 100
        return f"glance {i + 1}: ({x:.1f}, {y:.1f}) cm\npad stops at z {z:.1f} cm"
    parts = [f"{n} {v * 100:.1f} cm" if n in ("x", "y") else f"{n} {np.degrees(v):.0f} deg"
             for n, v in zip(names, ep.glance[i])]
    return f"glance {i + 1}: " + ", ".join(parts) + f"\npad at z {ep.pose[i, 2] * 100:.1f} cm"


def _draw_pressure(ax, pressure, title=None, fontsize=7):
    # image rows = taxel i (pad x), columns = taxel j (pad y): show x right, y up (as render.write_atlas)
    ax.imshow(pressure.T, origin="lower", vmin=0, vmax=1, cmap="inferno", interpolation="nearest")
    ax.set_xticks([]); ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=fontsize)


def _draw_probs(ax, ep: Episode, t: int, table: GlanceTable, stop: bool, first: bool):
    k = ep.probs.shape[1]
    p = ep.probs[t]
    colors = ["tab:green" if c == ep.object_index else "0.6" for c in range(k)]
    bars = ax.bar(np.arange(k), p, color=colors, width=0.8)
    top = int(np.argmax(p))
    bars[top].set_edgecolor("black"); bars[top].set_linewidth(1.4)
    ax.set_ylim(0, 1.05)
    ax.set_xlim(-0.7, k - 0.3)
    ax.set_xticks(np.arange(k))
    ax.set_xticklabels([str(c) for c in range(k)], fontsize=5 if k > 8 else 7)
    ax.tick_params(axis="y", labelsize=6)
    if first:
        ax.set_ylabel("p(class) after the glance", fontsize=7)
    else:
        ax.set_yticklabels([])
    forced = " (forced)" if ep.forced[t] else ""
    if stop and t == ep.n_glances:
        ax.set_title(f"STOP{forced}: {table.object_names[ep.label]}\n{_verdict(ep)}", fontsize=8,
                     color=_verdict_color(ep), fontweight="bold")
        for s in ax.spines.values():
            s.set_edgecolor(_verdict_color(ep)); s.set_linewidth(2)
    else:
        ax.set_title(f"p(STOP) {ep.p_stop[t]:.2f}{forced}\nargmax {table.object_names[top]}", fontsize=7)
    ax.set_xlabel("class (true: green)", fontsize=6)


def _wrap(lines, width_in: float, fontsize: float = 9) -> str:
    """Lines wrapped to a figure `width_in` inches wide (about 0.6 em per character)."""
    chars = max(40, int(width_in * 72 / (0.6 * fontsize)))
    return "\n".join(textwrap.fill(line, chars) for line in lines)


def _view_note(view_note: str | None) -> str:
    return "top view: " + (f"schematic from the object geometry ({view_note})" if view_note
                           else "MuJoCo render (orthographic)")


def _headline(run: LoadedRun, ep: Episode, view: TopView, shown: int, stop: bool) -> str:
    c = run.config
    epoch = f"{run.which} epoch {run.epoch}" + (" (pre-training only)" if run.epoch == 0 else "")
    obj = ep.object_name
    if run.objects.kind == "composite":
        obj += " " + str(tuple(run.objects.features[ep.object_index]))
    return _wrap([f"{run.run_dir.name}: {c.model.seq} policy (deterministic), seed {c.seed + run.seed_index}, "
                  f"{epoch} of {c.train.epochs}",
                  f"object {ep.object_index} = {obj}: " + (
                      f"STOP after {ep.n_glances} glance{'s' if ep.n_glances != 1 else ''} -> "
                      f"{run.table.object_names[ep.label]} ({_verdict(ep)}), reward {ep.reward:.3f}" if stop
                      else f"glance {shown} of the episode"),
                  _view_note(view.note if view.schematic else None) + _shift_note(ep)], figure_size(ep.n_glances)[0])


def _shift_note(ep: Episode) -> str:
    dx, dy = (100 * float(v) for v in ep.object_shift)
    return f"; the object moved by ({dx:+.1f}, {dy:+.1f}) cm this episode" if dx or dy else ""


def draw_episode(fig, run: LoadedRun, ep: Episode, view: TopView, shown: int | None = None, stop: bool = True):
    """Draw the episode figure into `fig` (sized figure_size(ep.n_glances)); `shown` glances (default all),
    `stop` marks the decision."""
    n = ep.n_glances
    shown = n if shown is None else shown
    fig.clear()
    fig.set_layout_engine("constrained")
    gs = fig.add_gridspec(2, 1 + n, width_ratios=[TOP_W] + [COL_W] * n, height_ratios=[1.0, 1.15])
    _draw_top(fig.add_subplot(gs[:, 0]), view, ep, run.table, run.objects, shown, stop)
    for i in range(n):
        ax_p, ax_b = fig.add_subplot(gs[0, 1 + i]), fig.add_subplot(gs[1, 1 + i])
        if i >= shown:
            ax_p.set_axis_off(); ax_b.set_axis_off()
            continue
        _draw_pressure(ax_p, ep.pressure[i], _glance_title(ep, i, run.table))
        _draw_probs(ax_b, ep, i + 1, run.table, stop, first=i == 0)
    fig.suptitle(_headline(run, ep, view, shown, stop), fontsize=9)


def draw_sheet(fig, run: LoadedRun, episodes: list[Episode], views: TopViews):
    """The contact sheet into `fig` (sized sheet_size(K, longest episode)): per object its top view with the
    glances, each glance's pressure image, the probabilities after each glance as a heat map (classes
    down, glances across; true class boxed green, the STOP's prediction marked) and the outcome."""
    plt = _plt()
    m = max(ep.n_glances for ep in episodes)
    k = len(episodes)
    fig.clear()
    w, h = sheet_size(k, m)
    # Plain margins rather than a layout engine: the sheet's geometry is fixed by sheet_size.
    left = 0.35 / w
    fig.subplots_adjust(left=left, right=1 - 0.05 / w, top=1 - SHEET_TITLE_H / h, bottom=0.15 / h,
                        wspace=0.12, hspace=0.25)
    heat_w = SHEET_HEAT_PAD + SHEET_HEAT_COL_W * m
    ratios = [SHEET_TOP_W] + [SHEET_COL_W] * m + [heat_w, w - SHEET_TOP_W - SHEET_COL_W * m - heat_w]
    gs = fig.add_gridspec(k, len(ratios), width_ratios=ratios)
    schematic = False
    for r, ep in enumerate(episodes):
        view = views(ep.object_index)
        schematic |= view.schematic
        ax = fig.add_subplot(gs[r, 0])
        _draw_top(ax, view, ep, run.table, run.objects, ep.n_glances, True, compact=True)
        ax.set_ylabel(f"{ep.object_index}: {ep.object_name}", fontsize=7)
        for i in range(m):
            axp = fig.add_subplot(gs[r, 1 + i])
            if i < ep.n_glances:
                _draw_pressure(axp, ep.pressure[i], f"{i + 1}" if r == 0 else None)
            else:
                axp.set_axis_off()
        axh = fig.add_subplot(gs[r, 1 + m])
        heat = np.full((ep.probs.shape[1], m), np.nan)
        heat[:, : ep.n_glances] = ep.probs[1:].T
        axh.imshow(heat, vmin=0, vmax=1, cmap="viridis", aspect="auto", interpolation="nearest")
        axh.add_patch(plt.Rectangle((-0.45, ep.object_index - 0.45), m - 0.1, 0.9, fill=False, ec="lime", lw=1.2,
                                    clip_on=False))
        axh.plot([ep.n_glances - 1], [ep.label], marker="s", ms=5, mfc="none", mec=_verdict_color(ep), mew=1.5)
        axh.set_xticks(np.arange(m)); axh.set_xticklabels([str(i + 1) for i in range(m)], fontsize=5)
        axh.set_yticks([]); axh.tick_params(length=0)
        if r == 0:
            axh.set_title("p(class) by glance\n(true class boxed)", fontsize=7)
        axt = fig.add_subplot(gs[r, 2 + m])
        axt.set_axis_off()
        feats = f"\n{tuple(run.objects.features[ep.object_index])}" if run.objects.kind == "composite" else ""
        axt.text(0.02, 0.5, f"STOP after {ep.n_glances}{feats}\n-> {run.table.object_names[ep.label]}: "
                 f"{_verdict(ep)}\nreward {ep.reward:.3f}", fontsize=7, va="center", color=_verdict_color(ep))
    c = run.config
    acc = np.mean([ep.correct for ep in episodes])
    glances = np.mean([ep.n_glances for ep in episodes])
    fig.suptitle(_wrap([f"{run.run_dir.name}: {c.model.seq} policy (deterministic), seed {c.seed + run.seed_index}, "
                        f"{run.which} epoch {run.epoch} of {c.train.epochs}: accuracy {100 * acc:.1f} %, "
                        f"{glances:.2f} glances on average",
                        _view_note(views.failure if schematic else None)
                        + "; heat map: the classifier after each glance, classes 0.. down, the STOP's "
                        "prediction a square"
                        + ("; each object drawn where its episode put it (random shift or offset)"
                           if any(np.any(e.object_shift) for e in episodes) else "")], w, 8), fontsize=8)


# ---------------------------------------------------------------------------------------- files


def _atomic(out: Path, write) -> None:
    """write(tmp_path) then rename onto `out`: a failure leaves no file (and never half of one)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{out.stem}-", suffix=out.suffix, dir=out.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_episode(run: LoadedRun, ep: Episode, view: TopView, out: str | Path) -> Path:
    """The episode figure as a still picture (format from the suffix: .png, .pdf, .svg)."""
    plt = _plt()
    out = Path(out)
    fig = plt.figure(figsize=figure_size(ep.n_glances), dpi=DPI)
    try:
        draw_episode(fig, run, ep, view)
        _atomic(out, lambda p: fig.savefig(p, dpi=DPI))
    finally:
        plt.close(fig)
    return out


def write_gif(run: LoadedRun, ep: Episode, view: TopView, out: str | Path) -> Path:
    """The episode as a GIF: frame i shows glances 1..i, the last frame the STOP (N + 1 frames)."""
    from matplotlib.animation import PillowWriter  # noqa: PLC0415

    plt = _plt()
    out = Path(out)
    fig = plt.figure(figsize=figure_size(ep.n_glances), dpi=DPI)

    def write(path):
        writer = PillowWriter(fps=GIF_FPS)
        with writer.saving(fig, str(path), DPI):
            for shown in range(1, ep.n_glances + 1):
                draw_episode(fig, run, ep, view, shown=shown, stop=False)
                writer.grab_frame()
            draw_episode(fig, run, ep, view, stop=True)
            writer.grab_frame()
    try:
        _atomic(out, write)
    finally:
        plt.close(fig)
    return out


def write_sheet(run: LoadedRun, episodes: list[Episode], views: TopViews, out: str | Path) -> Path:
    plt = _plt()
    out = Path(out)
    fig = plt.figure(figsize=sheet_size(len(episodes), max(ep.n_glances for ep in episodes)), dpi=DPI)
    try:
        draw_sheet(fig, run, episodes, views)
        _atomic(out, lambda p: fig.savefig(p, dpi=DPI))
    finally:
        plt.close(fig)
    return out


STILL_SUFFIXES = (".png", ".pdf", ".svg")
OUT_SUFFIXES = STILL_SUFFIXES + (".gif",)


def check_out(out: str | Path, sheet: bool) -> Path:
    """ReplayError unless `out` can be written: a known suffix, an existing writable directory, not a
    directory itself; a GIF is one episode's (not the contact sheet's)."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in OUT_SUFFIXES:
        raise ReplayError(f"--out {out}: use a name ending in {', '.join(OUT_SUFFIXES)}")
    if sheet and suffix == ".gif":
        raise ReplayError(f"--out {out}: the --all contact sheet is a still picture ({', '.join(STILL_SUFFIXES)})")
    if out.is_dir():
        raise ReplayError(f"--out {out}: is a directory")
    parent = out.absolute().parent
    if not parent.is_dir():
        raise ReplayError(f"--out {out}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise ReplayError(f"--out {out}: not writable")
    return out


def replay(run_dir: str | Path, out: str | Path, *, object_index: int = 0, seed_index: int = 0,
           which: str = "best", sheet: bool = False, schematic: bool = False, table: GlanceTable | None = None,
           progress: bool = False) -> dict:
    """Check everything, then load the run, replay and write `out` (the episode of `object_index`, as a GIF
    when `out` ends in .gif, or with `sheet` every object's). Returns a summary for the CLI. Raises
    ReplayError (before anything is written) for bad input."""
    config = read_config(run_dir)
    check_indices(config, None if sheet else object_index, seed_index)
    out = check_out(out, sheet)
    run = load_run(run_dir, seed_index, which, table=table, progress=progress)
    episodes = replay_episodes(run)
    views = TopViews(run.objects, pixels=240 if sheet else 480, schematic=schematic)
    summary = dict(out=str(out), run=str(run.run_dir), params=f"{which} epoch {run.epoch}",
                   seed=config.seed + seed_index)
    if sheet:
        write_sheet(run, episodes, views, out)
        summary.update(objects=len(episodes), accuracy=float(np.mean([e.correct for e in episodes])),
                       avg_glances=float(np.mean([e.n_glances for e in episodes])),
                       pixels=list(pixel_size(sheet_size(len(episodes), max(e.n_glances for e in episodes)))))
        schematic_used = views.failure is not None
    else:
        ep = episodes[object_index]
        view = views(object_index)
        (write_gif if out.suffix.lower() == ".gif" else write_episode)(run, ep, view, out)
        summary.update(object=ep.object_name, glances=ep.n_glances, predicted=run.table.object_names[ep.label],
                       correct=ep.correct, reward=ep.reward, pixels=list(pixel_size(figure_size(ep.n_glances))))
        if out.suffix.lower() == ".gif":
            summary["frames"] = ep.n_glances + 1
        schematic_used = view.schematic
    summary["top_view"] = f"schematic ({views.failure})" if schematic_used else "mujoco"
    if views.detail:
        summary["gl_error"] = views.detail
    return summary
