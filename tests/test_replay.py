"""`hapticjax replay`: episode pictures of a trained run (a tiny real run, trained once for the session).

The run (conftest's `tiny_run`, trained once per test run) forces three glances before STOP is allowed
(min_glances=3) so its episodes have several glance columns and the GIF several frames; everything else
is the brief's tiny budget, 2 seeds; these tests replay seed 0.
"""

import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapticjax import cli

from conftest import TINY_RUN, cli_in_process

MIN_GLANCES = TINY_RUN["min_glances"]


@pytest.fixture(scope="module")
def run_dir(tiny_run):
    """conftest's session-wide tiny run (2 seeds, min_glances=MIN_GLANCES), shared with test_bench."""
    return tiny_run


@pytest.fixture(scope="module")
def eval_report(run_dir):
    """eval.json's entry for seed 0 (what replay draws by default: --seed-index 0), with its last-epoch
    entry as "final_epoch"."""
    ev = json.loads((run_dir / "eval.json").read_text())
    return dict(ev["seeds"][0], final_epoch=ev["final_epoch"]["seeds"][0])


def replay_cli(*args, env=None, timeout=600):
    """The CLI in a fresh process: render.py picks MuJoCo's GL backend before mujoco is first imported,
    which in this test process other modules did long ago."""
    r = subprocess.run([sys.executable, "-m", "hapticjax.cli", "replay", "--quiet", *map(str, args)],
                       capture_output=True, text=True, timeout=timeout, env=None if env is None else {**os.environ, **env})
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def png_size(path):
    from PIL import Image
    with Image.open(path) as im:
        assert im.format == "PNG"
        return im.size


def test_replayed_episodes_are_the_evaluated_ones(run_dir, eval_report, real_table):
    """Every object's replayed episode has the glances and the outcome eval.json reports for it, for the
    best and the last epoch's parameters; the recorded probabilities are the classifier's."""
    from hapticjax import replay as R
    from hapticjax.table import lookup

    for which, report in (("best", eval_report), ("last", eval_report["final_epoch"])):
        run = R.load_run(run_dir, which=which, table=real_table)
        assert run.epoch == (eval_report["best_epoch"] if which == "best" else 2)
        eps = R.replay_episodes(run)
        assert [e.object_name for e in eps] == list(real_table.object_names)
        for ep in eps:
            per = report["per_object"][ep.object_name]
            assert ep.n_glances == per["glances"] >= MIN_GLANCES
            assert float(ep.correct) == per["accuracy"]
            assert ep.correct == (ep.label == ep.object_index)
            assert ep.pressure.shape == (ep.n_glances, 16, 16) and ep.pose.shape == (ep.n_glances, 7)
            assert ep.probs.shape == (ep.n_glances + 1, 13)
            np.testing.assert_allclose(ep.probs.sum(-1), 1.0, rtol=1e-6)
            assert ep.forced[:MIN_GLANCES].all() and 0 <= ep.p_stop.min() <= ep.p_stop.max() <= 1
            # what each glance recorded is the table's entry at the commanded glance (no noise, no offset)
            lo, hi = np.asarray(real_table.lo), np.asarray(real_table.hi)
            for g, pressure, pose in zip(ep.glance, ep.pressure, ep.pose):
                want = lookup(real_table, ep.object_index, jnp.asarray(2 * (g - lo) / (hi - lo) - 1, jnp.float32))
                np.testing.assert_array_equal(pressure, want[0])
                np.testing.assert_array_equal(pose, want[1])
        assert np.mean([e.correct for e in eps]) == pytest.approx(report["accuracy"])
        assert np.mean([e.n_glances for e in eps]) == pytest.approx(report["avg_glances"])


def test_record_leaves_the_rollout_unchanged(run_dir, real_table):
    from hapticjax import env as env_lib
    from hapticjax import replay as R
    from hapticjax.train import rollout

    run = R.load_run(run_dir, table=real_table)
    env_params = env_lib.make_params(run.config.env)
    objects = jnp.arange(13, dtype=jnp.int32)
    go = lambda record: rollout(run.model, run.params, jax.random.PRNGKey(3), env_params, real_table, 13,
                                run.config.env.horizon, object_index=objects, record=record)
    plain, rec = go(False), go(True)
    assert plain.record is None and set(rec.record) == {"cls_logits", "decision_logits", "pressure", "pose", "shift",
                                                        "offset"}
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(rec.replace(record=None))):
        np.testing.assert_array_equal(a, b)
    # the recorded logits are the ones the rollout's own classification loss used (at every live step:
    # the points after the whole batch classified are skipped, zeros in both)
    log_p = jax.nn.log_softmax(rec.record["cls_logits"])                       # [T + 1, B, K]
    ce = -jnp.take_along_axis(log_p, objects[None, :, None], axis=-1)[..., 0]
    live = np.asarray(rec.live)
    np.testing.assert_allclose(np.asarray(ce)[live], np.asarray(rec.cls_ce)[live], rtol=1e-5, atol=1e-6)


def test_a_shifted_episode_records_where_the_env_put_the_object(run_dir, real_table):
    """With the env's random shift on, the rollout records each episode's cell shift (the one env.reset
    drew from the same key), and the replayed episode converts it into the world displacement the
    picture moves the object by. The table: the grid-7 composite table blanked but for its centre cell,
    so every object has room to move 3 cells each way."""
    import dataclasses

    from hapticjax import env as env_lib
    from hapticjax import replay as R
    from hapticjax.train import rollout

    p = np.zeros_like(np.asarray(real_table.pressure))
    p[:, 3, 3] = np.asarray(real_table.pressure)[:, 3, 3] + 0.1
    table = real_table.replace(pressure=jnp.asarray(p), footprint=None)
    run = R.load_run(run_dir, table=table)
    env_params = env_lib.make_params(dataclasses.replace(run.config.env, random_shift=True))
    objects = jnp.arange(13, dtype=jnp.int32)
    key = jax.random.PRNGKey(11)
    rec = jax.jit(lambda prm, k, t: rollout(run.model, prm, k, env_params, t, 13, run.config.env.horizon,
                                            object_index=objects, record=True))(run.params, key, table).record
    reset_keys = jax.random.split(jax.random.split(key)[0], 13)
    _, state = jax.vmap(env_lib.reset, (0, None, None, 0))(reset_keys, env_params, table, objects)
    np.testing.assert_array_equal(np.asarray(rec["shift"][0]), np.asarray(state.shift))
    np.testing.assert_array_equal(np.asarray(rec["shift"][-1]), np.asarray(state.shift))   # one per episode
    assert np.abs(np.asarray(state.shift)).max() > 0 and np.abs(np.asarray(state.shift)).max() <= 3
    moved = R.object_shift(table, np.asarray(state.shift[0]), np.asarray(state.offset[0]))
    np.testing.assert_allclose(moved, np.asarray(state.shift[0]) * 0.05, atol=1e-7)   # grid 7: 5 cm cells


def test_the_top_view_draws_the_object_where_the_episode_put_it(run_dir, real_table):
    """The render is placed at the object's displacement (the picture before this showed every object
    at its table place, so glances seemed to land on objects they missed), and the title says so."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hapticjax import replay as R

    run = R.load_run(run_dir, table=real_table)
    ep = R.Episode(object_index=0, object_name="object0", pressure=np.zeros((1, 16, 16), np.float32),
                   pose=np.array([[0.0, 0.0, 0.02, 1.0, 0.0, 0.0, 0.0]], np.float32), glance=np.zeros((1, 2)),
                   probs=np.full((2, 13), 1 / 13), p_stop=np.array([0.0, 1.0]), forced=np.array([True, True]),
                   label=0, correct=True, reward=0.95, object_shift=np.array([0.05, -0.1]))
    view = R.TopView(half_extent=0.17, image=np.zeros((8, 8, 3)))
    fig = plt.figure(figsize=R.figure_size(1))
    R.draw_episode(fig, run, ep, view)
    (image,) = [im for ax in fig.axes for im in ax.images if im.get_array().shape == (8, 8, 3)]
    np.testing.assert_allclose(image.get_extent(), (-0.12, 0.22, -0.27, 0.07))
    assert "moved by (+5.0, -10.0) cm" in fig.get_suptitle().replace("\n", " ")
    plt.close(fig)


def test_png_size_follows_the_episode_length(run_dir, eval_report, tmp_path):
    from hapticjax import replay as R

    k = 5
    n = int(eval_report["per_object"][f"object{k}"]["glances"])
    out = tmp_path / "episode.png"
    got = replay_cli("--run", run_dir, "--object", k, "--out", out)
    w, h = R.figure_size(n)
    assert png_size(out) == (round(w * R.DPI), round(h * R.DPI)) == tuple(got["pixels"])
    assert (round(w * R.DPI), round(h * R.DPI)) == (440 + 210 * n, 500)
    assert got["glances"] == n and got["object"] == f"object{k}"
    assert got["correct"] == (eval_report["per_object"][f"object{k}"]["accuracy"] == 1.0)
    assert got["top_view"] == "mujoco" or got["top_view"].startswith("schematic (offscreen GL unavailable")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episode.png"]       # no temporary file left


def test_all_writes_a_contact_sheet(run_dir, eval_report, tmp_path):
    from hapticjax import replay as R

    out = tmp_path / "sheet.png"
    # in this process (conftest.cli_in_process): the schematic view needs no GL
    r = cli_in_process("replay", "--quiet", "--run", run_dir, "--all", "--schematic", "--out", out)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    m = int(max(v["glances"] for v in eval_report["per_object"].values()))
    w, h = R.sheet_size(13, m)
    assert png_size(out) == (round(w * R.DPI), round(h * R.DPI)) == tuple(got["pixels"])
    assert round(h * R.DPI) == round(100 * (R.SHEET_TITLE_H + 13 * R.SHEET_ROW_H))   # one row per object
    assert got["objects"] == 13 and got["accuracy"] == pytest.approx(eval_report["accuracy"])
    assert got["top_view"] == "schematic (schematic view requested)"


def test_gif_has_a_frame_per_glance_and_the_stop_and_falls_back_without_gl(run_dir, eval_report, tmp_path):
    """MUJOCO_GL=disable is MuJoCo's own switch for no GL: the top view falls back to the schematic."""
    from PIL import Image, ImageSequence

    from hapticjax import replay as R

    n = int(eval_report["per_object"]["object2"]["glances"])
    out = tmp_path / "episode.gif"
    got = replay_cli("--run", run_dir, "--object", 2, "--out", out, env={"MUJOCO_GL": "disable"})
    assert got["top_view"] == "schematic (offscreen GL unavailable)" and "MUJOCO_GL" in got["gl_error"]
    with Image.open(out) as im:
        assert im.format == "GIF"
        frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
    assert len(frames) == n + 1 == got["frames"]
    w, h = R.figure_size(n)
    assert frames[0].shape == (round(h * R.DPI), round(w * R.DPI), 3)
    assert all(np.any(a != b) for a, b in zip(frames, frames[1:]))    # every frame shows something new


def test_schematic_footprints_match_the_geometry():
    from hapticjax import replay as R
    from hapticjax.world.objects import load_object_set

    comp = load_object_set("composite")
    shapes = R.schematic_shapes(comp, 0)          # object0: ridge, ridge, cross, plate
    bounds = lambda p: (p.min(0), p.max(0))
    plate = [p for p, top in shapes if top == pytest.approx(0.02) and len(p) == 4]
    assert len(plate) == 1                        # the 7 x 7 cm plate in socket 3 at (0.1, -0.1), top 2 cm
    np.testing.assert_allclose(bounds(plate[0]), ([0.065, -0.135], [0.135, -0.065]), atol=1e-9)
    ridges = [p for p, top in shapes if top == pytest.approx(0.025)]
    lo, hi = bounds(min(ridges, key=lambda p: p[:, 0].mean()))   # socket 0's ridge along y: 2.5 x 8.5 cm
    np.testing.assert_allclose([lo, hi], [[-0.1125, 0.0575], [-0.0875, 0.1425]], atol=2e-4)
    dome = R.schematic_shapes(comp, 1)            # object1's dome (socket 0): rim of 4.77 cm radius at z = 0
    rim = max(dome, key=lambda s: np.ptp(s[0][:, 0]))[0]
    assert np.ptp(rim[:, 0]) == pytest.approx(2 * np.sqrt(0.05 ** 2 - 0.015 ** 2), rel=1e-2)
    cube = R.schematic_shapes(load_object_set("ham"), 0)
    assert np.ptp(cube[-1][0], axis=0) == pytest.approx([0.04, 0.04])   # the 4 cm cube above its post


def test_pad_footprint_level_and_tilted():
    from hapticjax import replay as R

    level = R.pad_footprint(np.array([0.1, -0.1, 0.02, 1, 0, 0, 0]))
    np.testing.assert_allclose([level.min(0), level.max(0)], [[0.06, -0.14], [0.14, -0.06]], atol=1e-9)
    a = np.radians(60)   # tilted 60 degrees about y: x extent shrinks to cos 60
    tilted = R.pad_footprint(np.array([0.0, 0.0, 0.1, np.cos(a / 2), 0, np.sin(a / 2), 0]))
    assert np.ptp(tilted[:, 0]) == pytest.approx(0.08 * np.cos(a)) and np.ptp(tilted[:, 1]) == pytest.approx(0.08)


@pytest.mark.parametrize("case", ["missing_run", "not_a_run", "no_checkpoint", "object_high", "object_negative",
                                  "seed_index", "out_missing_dir", "out_parent_is_file", "out_is_dir",
                                  "out_suffix", "all_gif", "object_and_all", "params"])
def test_bad_input_exits_2_and_writes_nothing(case, run_dir, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(run_dir / "config.json", bare / "config.json")
    (tmp_path / "file.txt").write_text("x")
    out = tmp_path / "out.png"
    argv = {
        "missing_run": ["--run", tmp_path / "nope", "--out", out],
        "not_a_run": ["--run", empty, "--out", out],
        "no_checkpoint": ["--run", bare, "--out", out],
        "object_high": ["--run", run_dir, "--object", 13, "--out", out],
        "object_negative": ["--run", run_dir, "--object", -1, "--out", out],
        "seed_index": ["--run", run_dir, "--seed-index", 2, "--out", out],
        "out_missing_dir": ["--run", run_dir, "--out", tmp_path / "no" / "out.png"],
        "out_parent_is_file": ["--run", run_dir, "--out", tmp_path / "file.txt" / "out.png"],
        "out_is_dir": ["--run", run_dir, "--out", empty / "x.png"],
        "out_suffix": ["--run", run_dir, "--out", tmp_path / "out.jpg"],
        "all_gif": ["--run", run_dir, "--all", "--out", tmp_path / "out.gif"],
        "object_and_all": ["--run", run_dir, "--all", "--object", 1, "--out", out],
        "params": ["--run", run_dir, "--params", "worst", "--out", out],
    }[case]
    if case == "out_is_dir":
        (empty / "x.png").mkdir()
    before = sorted(p for p in tmp_path.rglob("*")), sorted(p for p in run_dir.rglob("*"))
    assert cli.main(["replay", *map(str, argv)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("hapticjax: error:"), err
    assert (sorted(p for p in tmp_path.rglob("*")), sorted(p for p in run_dir.rglob("*"))) == before
