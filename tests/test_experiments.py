"""The experiment commands end to end at a tiny budget (grid 7, 2 epochs x 50 episodes, 2 seeds, 40
pre-training sequences per object of lengths 1..2): each writes well-formed files. Numbers are not
checked against the paper here (a tiny budget learns nothing); the schema and the value ranges are."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from experiments import figures, ham, sweep_b, table3  # noqa: E402
from experiments.rundirs import run_provenance, train_run  # noqa: E402
from experiments.script import ExperimentError, run_main  # noqa: E402

TINY = ["--grid", "7", "--epochs", "2", "--episodes", "50", "--batch-size", "25", "--pretrain-sequences", "40",
        "--pretrain-max-len", "2", "--eval-episodes", "2", "--final-eval-episodes", "2", "--seeds", "2", "--quiet"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
STAT_KEYS = ("accuracy", "avg_glances", "avg_reward")


def assert_png(path: Path):
    assert path.exists(), path
    data = path.read_bytes()
    assert len(data) > 1000 and data[:8] == PNG_MAGIC, path


def assert_stat(stat, lo, hi):
    assert set(stat) == {"mean", "sd"}
    assert lo - 1e-6 <= stat["mean"] <= hi + 1e-6 and stat["sd"] >= 0.0


def assert_row(row, seeds=2, n_max=10, penalty=-0.05):
    assert row["mode"] in ("fixed", "dynamic") and row["seeds"] == seeds
    assert (row["n"] is None) == (row["mode"] == "dynamic")
    assert_stat(row["accuracy"], 0.0, 1.0)
    if row["mode"] == "fixed":
        assert row["avg_glances"] == {"mean": float(row["n"]), "sd": 0.0}
    else:
        assert_stat(row["avg_glances"], 1.0, n_max)       # min_glances 1 forces one glance
    assert_stat(row["avg_reward"], -1.0 + n_max * penalty, 1.0 + penalty)
    for k in STAT_KEYS:
        assert len(row["per_seed"][k]) == seeds


@pytest.fixture(scope="module")
def table3_run(tmp_path_factory, real_table):
    """table3.py on LSTM, N = 1 and dynamic (the grid-7 table comes from the cache real_table fills)."""
    d = tmp_path_factory.mktemp("table3")
    argv = TINY + ["--seq", "lstm", "--modes", "1", "dynamic", "--checkpoint-every", "1", "--snapshot-epochs", "1",
                   "--out-dir", str(d / "runs"), "--results-dir", str(d / "results")]
    assert table3.main(argv) == 0
    return d, argv


def test_table3_writes_rows_with_paper_numbers_and_bounds(table3_run, capsys):
    d, argv = table3_run
    rows = json.loads((d / "results" / "table3.json").read_text())
    assert isinstance(rows, list) and [(r["seq"], r["mode"], r["n"]) for r in rows] == \
        [("lstm", "fixed", 1), ("lstm", "dynamic", None)]
    for r in rows:
        assert_row(r)
        assert set(r["paper"]) == set(r["bound"]) == set(STAT_KEYS)
        assert r["generated"]["machine"]["platform"] == "cpu" and r["generated"]["command"].startswith("python experiments/table3.py")
        assert r["provenance"][0]["status"] == "trained" and r["epoch"] == 2
    fixed, dyn = rows
    assert fixed["paper"]["accuracy"] == pytest.approx(0.3639) and fixed["bound"]["accuracy"] == pytest.approx(5 / 13)
    assert dyn["bound"]["avg_glances"] == pytest.approx(33 / 13) and dyn["bound"]["avg_reward"] == pytest.approx(1 - 0.05 * 33 / 13)
    assert dyn["paper"] == {"accuracy": 1.0, "avg_glances": 2.74, "avg_reward": 0.862}
    assert fixed["target"]["met"] == (fixed["accuracy"]["mean"] >= 5 / 13 - 1e-9)
    md = (d / "results" / "table3.md").read_text()
    assert "| 1 | lstm |" in md and "| dynamic | lstm |" in md and "| dynamic | optimal |" in md
    assert "36.39 %" in md and "38.46 %" in md and "2.538" in md and "python experiments/table3.py" in md
    # the run directories stay (metrics for Fig. 6, snapshots for Fig. 7)
    runs = d / "runs"
    assert len((runs / "lstm-dynamic" / "metrics.jsonl").read_text().splitlines()) == 2
    assert sorted(p.name for p in (runs / "lstm-dynamic" / "snapshots").iterdir()) == ["1", "2"]
    assert not (runs / "lstm-n1" / "snapshots").exists()
    # a rerun skips complete runs and reproduces the rows
    capsys.readouterr()
    assert table3.main(argv) == 0
    assert capsys.readouterr().out.count("skipped") == 2
    again = json.loads((d / "results" / "table3.json").read_text())
    strip = lambda rs: [{k: v for k, v in r.items() if k != "generated"} for r in rs]
    assert strip(again) == strip(rows)


def test_table3_no_train_tabulates_complete_runs_and_lists_the_rest(table3_run, tmp_path, capsys):
    """--no-train assembles a table from runs made elsewhere (a GPU's tarball) or still training."""
    d, argv = table3_run
    out = tmp_path / "res"
    argv = [a if a != str(d / "results") else str(out) for a in argv]
    modes = argv.index("--modes")
    argv = argv[:modes + 1] + ["1", "2", "dynamic"] + argv[modes + 3:] + ["--no-train"]
    capsys.readouterr()
    assert table3.main(argv) == 0
    printed = capsys.readouterr().out
    assert "not run" in printed and printed.count("skipped") == 2
    assert not (d / "runs" / "lstm-n2").exists()           # nothing was trained
    rows = json.loads((out / "table3.json").read_text())
    assert [(r["mode"], r["n"]) for r in rows] == [("fixed", 1), ("dynamic", None)]
    md = (out / "table3.md").read_text()
    assert "Not run yet" in md and "lstm-n2" in md


def test_train_run_skips_complete_resumes_unfinished_and_refuses_other_options(tmp_path, monkeypatch):
    """train_run's decisions and provenance, with run_training faked (its own resume is test_run's)."""
    import hapticjax.run as R
    from hapticjax.config import make_config

    calls = []
    def fake_run_training(config, out, *, resume, progress, table, on_epoch, pretrain_cache):
        calls.append(resume)
        assert Path(pretrain_cache) == Path(out).parent / ".pretrained"   # runs of one --out-dir share it
        config.save(Path(out) / "config.json")
        if len(calls) == 1:
            raise KeyboardInterrupt                                  # cut before eval.json
        seeds = [dict(accuracy=1.0, avg_glances=2.5, avg_reward=0.87)]
        report = dict(final_epoch=dict(seeds=seeds))
        (Path(out) / "eval.json").write_text(json.dumps(report))
        return report
    monkeypatch.setattr(R, "run_training", fake_run_training)
    cfg = make_config(grid=7, epochs=2)
    run = tmp_path / "run"
    run.mkdir()
    with pytest.raises(KeyboardInterrupt):
        train_run(cfg, run, table=None, script="t", argv=[], progress=False)
    assert run_provenance(run) == []                                 # nothing trained to the end
    _, status = train_run(cfg, run, table=None, script="t", argv=["--x"], progress=False)
    assert status == "resumed" and calls == [False, True]
    _, status = train_run(cfg, run, table=None, script="t", argv=[], progress=False)
    assert status == "skipped" and len(calls) == 2
    (hist,) = run_provenance(run)
    assert hist["status"] == "resumed" and hist["command"] == "python experiments/t.py --x" and hist["wall_s"] >= 0
    with pytest.raises(ExperimentError, match="env.b: 0.25 there, 0.5 asked"):
        train_run(make_config(grid=7, epochs=2, b=0.5), run, table=None, script="t", argv=[], progress=False)
    (run / "eval.json").write_text(json.dumps(dict(final_epoch=dict(accuracy=1.0))))   # an older eval.json
    with pytest.raises(ExperimentError, match="no per-seed final-epoch results"):
        train_run(cfg, run, table=None, script="t", argv=[], progress=False)


def test_figures_from_the_table3_runs(table3_run):
    d, _ = table3_run
    res = d / "figs"
    assert figures.main(["--runs-dir", str(d / "runs"), "--results-dir", str(res), "--fig7-episodes", "200"]) == 0
    for name in ("fig6.png", "fig7.png", "confusion.png", "glances_per_object.png"):
        assert_png(res / name)
    out = json.loads((res / "figures.json").read_text())
    assert list(out["runs"]) == ["lstm"]
    c = out["fig6"]["curves"]["lstm"]
    assert c["epoch"] == [1, 2] and len(c["accuracy"]["mean"]) == len(c["avg_glances"]["sd"]) == 2
    assert out["fig6"]["optimum_glances"] == pytest.approx(33 / 13)
    assert [p["epoch"] for p in out["fig7"]["lstm"]] == [1, 2]        # the kept snapshots
    for p in out["fig7"]["lstm"]:
        assert 200 <= p["glances"] <= 2000 and 0.0 <= p["near_socket"] <= 1.0 and p["sigma"] > 0
    final = out["final"]["lstm"]
    assert [sum(row) for row in final["confusion"]] == [2] * 13           # 2 seeds x 1 episode per object
    assert final["label_agreement"] == 1.0                                  # recomputed labels = the rollout's
    eval_json = json.loads((d / "runs" / "lstm-dynamic" / "eval.json").read_text())["final_epoch"]
    assert final["accuracy"] == pytest.approx(eval_json["accuracy"])
    assert final["avg_glances"] == pytest.approx(eval_json["avg_glances"])
    from hapticjax.optimal import expected_glances
    from hapticjax.world.objects import composite_set
    assert out["n_opt"] == expected_glances(composite_set()).per_object


def test_snapshots_restore_through_the_runs_own_restore_path(table3_run, real_table):
    """Fig. 7's snapshots are read by hapticjax.run.restore_run_state: the snapshot of the last epoch
    holds the very parameters of the run's own last checkpoint; an epoch kept nowhere, or a snapshot of
    another model, is one line naming what there is."""
    import dataclasses

    import jax
    import numpy as np
    from hapticjax import run as R
    from experiments.rundirs import load_config
    from experiments.snapshots import SNAPSHOTS, available_epochs, restore_params

    d, _ = table3_run
    run_dir = d / "runs" / "lstm-dynamic"
    cfg = load_config(run_dir)
    assert available_epochs(run_dir) == [1, 2]
    snap = restore_params(run_dir, 2, cfg, real_table)                  # snapshots/2, looked at first
    own = R.restore_run_state(R.open_run(run_dir), real_table).train.params   # checkpoints/2
    assert jax.tree.structure(snap) == jax.tree.structure(own)
    assert all(isinstance(a, np.ndarray) and np.array_equal(a, b)
               for a, b in zip(jax.tree.leaves(snap), jax.tree.leaves(own)))
    first = restore_params(run_dir, 1, cfg, real_table)                 # another epoch: other parameters
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(snap)))
    with pytest.raises(ExperimentError, match=r"no checkpoint of epoch 7 \(have: 1, 2\)"):
        restore_params(run_dir, 7, cfg, real_table)
    other = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, seq="transformer"))
    where = run_dir.absolute() / SNAPSHOTS
    with pytest.raises(R.RunDirError, match=re.escape(f"checkpoint 1 in {where} does not match")):
        restore_params(run_dir, 1, other, real_table)


def test_sweep_one_compiled_function_over_b_and_seeds(tmp_path, real_table, monkeypatch, capsys):
    res = tmp_path / "res"
    # 4 epochs: the checkpointed sweep below runs two calls of the same 2-epoch program (the second one
    # loaded from the compilation cache), where 3 would compile a 1-epoch program for the last call.
    argv = TINY + ["--epochs", "4", "--b", "0.1", "0.5", "--results-dir", str(res)]
    assert sweep_b.main(argv + ["--no-share-pretrain"]) == 0
    out = json.loads((res / "sweep_b.json").read_text())
    assert_png(res / "sweep_b.png")
    assert [r["b"] for r in out["rows"]] == [0.1, 0.5] and out["budget"]["runs"] == 4
    for r in out["rows"]:
        assert_row(dict(r, mode="dynamic", n=None), penalty=-2 * r["b"] / 10)
        assert r["optimum"]["avg_reward"] == pytest.approx(1 - 2 * r["b"] / 10 * 33 / 13)
        assert len(r["training_curve"]["glances"]) == 4
    t = out["timing"]
    assert t["wall_s"] >= t["compile_s"] + t["train_s"] > 0
    assert out["machine"]["platform"] == "cpu" and out["date"]

    # The default: pre-training once per seed (it does not depend on b), 2 epochs per compiled call, a
    # checkpoint after each. Interrupted after its first checkpoint, then resumed: the same runs.
    from hapticjax import checkpoint as ckpt
    real_save = ckpt.save
    def save_then_stop(mngr, step, state):
        real_save(mngr, step, state)
        raise KeyboardInterrupt
    shared = argv + ["--checkpoint-every", "2", "--out-dir", str(tmp_path / "sweep"),
                     "--results-dir", str(tmp_path / "shared")]
    monkeypatch.setattr(ckpt, "save", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        sweep_b.main(shared)
    monkeypatch.setattr(ckpt, "save", real_save)
    assert not (tmp_path / "shared" / "sweep_b.json").exists()
    assert sweep_b.main(shared) == 0
    got = json.loads((tmp_path / "shared" / "sweep_b.json").read_text())
    assert got["budget"]["share_pretrain"] and not out["budget"]["share_pretrain"]
    assert got["timing"]["pretrain_s"] == 0.0 < got["timing"]["pretrain_total_s"]   # restored, not redone
    assert got["timing"]["train_total_s"] > got["timing"]["train_s"] > 0
    for a, b in zip(out["rows"], got["rows"]):
        for k in STAT_KEYS:
            assert a["per_seed"][k] == pytest.approx(b["per_seed"][k], abs=1e-4)
        for k in ("reward", "glances"):
            assert a["training_curve"][k] == pytest.approx(b["training_curve"][k], abs=1e-4)
    # complete: a rerun restores the last checkpoint, trains nothing and reports the same rows
    assert sweep_b.main(shared) == 0
    again = json.loads((tmp_path / "shared" / "sweep_b.json").read_text())
    assert again["timing"]["train_s"] == 0.0 and again["timing"]["compile_s"] == 0.0
    assert [r["per_seed"] for r in again["rows"]] == [r["per_seed"] for r in got["rows"]]
    # the directory now holds this sweep: other options are refused, one line
    assert run_main("sweep_b", sweep_b.main, shared[:-2] + ["--b", "0.1", "0.7",
                                                           "--results-dir", str(res)]) == 2
    err = capsys.readouterr().err.strip()
    assert "holds a sweep with other options" in err and "b: [0.1, 0.5] there, [0.1, 0.7] asked" in err

    # --merge: two sweeps run apart (here the second one's rows moved to other b) join into one
    first = tmp_path / "shared" / "sweep_b.json"
    moved = dict(got, rows=[dict(r, b=r["b"] + 0.2) for r in got["rows"]], budget=dict(got["budget"], b=[0.3, 0.7]))
    (tmp_path / "moved.json").write_text(json.dumps(moved))
    merged = tmp_path / "merged"
    assert sweep_b.main(["--merge", str(first), str(tmp_path / "moved.json"), "--results-dir", str(merged)]) == 0
    m = json.loads((merged / "sweep_b.json").read_text())
    assert_png(merged / "sweep_b.png")
    assert [r["b"] for r in m["rows"]] == pytest.approx([0.1, 0.3, 0.5, 0.7])
    assert [r["source"] for r in m["rows"]] == [0, 1, 0, 1] and m["budget"]["runs"] == 8
    assert [s["path"] for s in m["sources"]] == [str(first), str(tmp_path / "moved.json")]
    assert m["rows"][1]["optimum"]["avg_reward"] == pytest.approx(1 - 2 * 0.3 / 10 * 33 / 13)  # its own b
    assert m["rows"][1]["per_seed"] == got["rows"][0]["per_seed"]
    # a b in two files, or a file made with other options, is refused with one line and nothing written
    for files, says in (([first, first], "b = 0.1 is in two of the files"),
                        ([first, tmp_path / "other.json"], "epochs: 3 there, 4 asked")):
        (tmp_path / "other.json").write_text(json.dumps(dict(moved, budget=dict(moved["budget"], epochs=3))))
        assert run_main("sweep_b", sweep_b.main, ["--merge", *map(str, files), "--results-dir",
                                                  str(tmp_path / "refused")]) == 2
        assert says in capsys.readouterr().err
        assert not (tmp_path / "refused" / "sweep_b.json").exists()


def test_sweep_merge_takes_table3_dynamic_rows_as_their_b(table3_run, tmp_path, capsys):
    """Table III's dynamic row is the sweep's training at its b (0.25): --merge takes it, its budget
    read off the row's own config; a sweep part made with another budget is refused."""
    from experiments.sweep_merge import table3_budget

    d, _ = table3_run
    t3 = d / "results" / "table3.json"
    dyn = next(r for r in json.loads(t3.read_text()) if r["mode"] == "dynamic")
    budget, config = table3_budget(dyn)
    assert budget["epochs"] == 2 and budget["seeds"] == 2 and budget["seq"] == "lstm" and config.env.b == 0.25
    part = dict(budget=dict(budget, b=[0.5], runs=2, share_pretrain=True), timing=dict(train_total_s=1.0),
                rows=[dict(b=0.5, seeds=2, **{k: dyn[k] for k in ("accuracy", "avg_glances", "avg_reward",
                                                                   "per_seed", "stochastic")})])
    (tmp_path / "part.json").write_text(json.dumps(part))
    out = tmp_path / "out"
    assert sweep_b.main(["--merge", str(t3), str(tmp_path / "part.json"), "--results-dir", str(out)]) == 0
    m = json.loads((out / "sweep_b.json").read_text())
    assert [r["b"] for r in m["rows"]] == [0.25, 0.5] and [r["source"] for r in m["rows"]] == [0, 1]
    assert m["rows"][0]["per_seed"] == dyn["per_seed"] and m["sources"][0]["kind"] == "table3"
    assert m["rows"][0]["optimum"]["avg_glances"] == pytest.approx(33 / 13)
    (tmp_path / "part.json").write_text(json.dumps(dict(part, budget=dict(part["budget"], adv_norm=not budget["adv_norm"]))))
    assert run_main("sweep_b", sweep_b.main, ["--merge", str(t3), str(tmp_path / "part.json"),
                                              "--results-dir", str(tmp_path / "no")]) == 2
    assert "adv_norm" in capsys.readouterr().err and not (tmp_path / "no" / "sweep_b.json").exists()
    # a Table III of both models and the paper preset gives only its row of --seq, default preset
    full = Path(__file__).resolve().parents[1] / "experiments" / "results" / "table3.json"
    rows = [r for r in json.loads(full.read_text()) if r["mode"] == "dynamic" and "config" in r]
    assert {(r["seq"], r["preset"]) for r in rows} >= {("lstm", "default"), ("transformer", "default")}
    assert sweep_b.main(["--merge", str(full), "--results-dir", str(tmp_path / "full")]) == 0
    got = json.loads((tmp_path / "full" / "sweep_b.json").read_text())
    assert len(got["rows"]) == 1 and got["budget"]["seq"] == "lstm"
    assert got["rows"][0]["per_seed"] == next(r for r in rows if (r["seq"], r["preset"]) == ("lstm", "default"))["per_seed"]
    assert run_main("sweep_b", sweep_b.main, ["--merge", str(t3), "--seq", "transformer",
                                              "--results-dir", str(tmp_path / "none")]) == 2
    assert "without a transformer dynamic row" in capsys.readouterr().err


def test_sweep_dir_is_taken_until_it_holds_checkpoints(tmp_path):
    """A sweep killed before its first checkpoint (during pre-training) left only sweep.json: a rerun
    with other options takes the directory. With checkpoints, other training options are refused, but
    the evaluation-only ones are not (a finished sweep may be re-evaluated)."""
    ident = lambda b, fe=100: dict(config=dict(train=dict(epochs=2, final_eval_episodes=fe)), b=b, seq="lstm")
    sweep_b.open_sweep_dir(tmp_path, ident([0.1]))
    sweep_b.open_sweep_dir(tmp_path, ident([0.5]))               # no checkpoint yet: taken
    assert json.loads((tmp_path / "sweep.json").read_text())["b"] == [0.5]
    (tmp_path / "checkpoints" / "2").mkdir(parents=True)
    sweep_b.open_sweep_dir(tmp_path, ident([0.5], fe=300))       # evaluation options may change
    with pytest.raises(ExperimentError, match=r"b: \[0.5\] there, \[0.1\] asked"):
        sweep_b.open_sweep_dir(tmp_path, ident([0.1]))
    (tmp_path / "sweep.json").unlink()
    with pytest.raises(ExperimentError, match="without their sweep.json"):
        sweep_b.open_sweep_dir(tmp_path, ident([0.5]))


# The HAM set at grid 4 (the last --grid wins), as test_glance_speed's HAM check: its table build runs
# the very program that check's default rollout runs (64 glances, one chunk), compiled once for both
# (they share a worker, conftest's TEST_UNITS; 157 s at grid 7 in a fresh-clone run, 2026-12-18).
HAM_TINY = TINY + ["--grid", "4"]


def test_ham_single_glance_and_dynamic(tmp_path, monkeypatch, ham_g4):
    """ham.py loads the grid-4 HAM table from the cache (conftest's ham_g4 build of this run)."""
    res = tmp_path / "res"
    argv = HAM_TINY + ["--seq", "lstm", "--out-dir", str(tmp_path / "runs"), "--results-dir", str(res)]
    assert ham.main(argv) == 0
    out = json.loads((res / "ham.json").read_text())
    rows = out["rows"]
    assert [(r["mode"], r["n"]) for r in rows] == [("fixed", 1), ("dynamic", None)]
    for r in rows:
        assert_row(r)
        assert r["objects"] == "ham" and r["param_names"] == ["x", "phi"] and len(r["per_object"]) == 4
    assert rows[0]["paper"] == {"accuracy": 0.98, "ham_accuracy": 0.54}
    md = (res / "ham.md").read_text()
    assert "98 %" in md and "54 %" in md and "| dynamic | lstm |" in md
    # --no-train tabulates the complete runs (e.g. trained on a GPU machine), builds no table, lists the rest
    import hapticjax.table
    def no_table(*a, **k):
        raise AssertionError("--no-train must not load or build a table")
    monkeypatch.setattr(hapticjax.table, "load_or_build_table", no_table)
    argv2 = HAM_TINY + ["--seq", "lstm", "transformer", "--out-dir", str(tmp_path / "runs"),
                    "--results-dir", str(tmp_path / "res2"), "--no-train"]
    assert ham.main(argv2) == 0
    out2 = json.loads((tmp_path / "res2" / "ham.json").read_text())
    assert [(r["seq"], r["n"]) for r in out2["rows"]] == [("lstm", 1), ("lstm", None)]
    for a, b in zip(rows, out2["rows"]):
        assert a["per_seed"] == b["per_seed"] and b["param_names"] == ["x", "phi"]
    assert out2["missing"] == [str(tmp_path / "runs" / m) for m in ("transformer-n1", "transformer-dynamic")]
    assert "Not run yet" in (tmp_path / "res2" / "ham.md").read_text()


@pytest.mark.parametrize("module, argv, match", [
    (table3, ["--b", "1.5"], "b must lie in the open interval"),
    (table3, ["--modes", "0"], "must be >= 1"),
    (table3, ["--modes", "12"], "needs --n-max >= 12"),
    (table3, ["--epochs", "20", "--checkpoint-every", "10", "--snapshot-epochs", "15"], "not checkpoint epochs"),
    (table3, ["--objects", "ham"], "feature tuples"),
    (figures, ["--runs-dir", "/nonexistent"], "no finished dynamic run"),
    (sweep_b, ["--b", "0"], "open interval"),
    (sweep_b, ["--episodes", "30"], "multiple of batch_size"),
    (ham, ["--seq", "gru"], "invalid choice"),
])
def test_bad_input_is_one_line_and_exit_2(module, argv, match, tmp_path, capsys):
    argv = argv + ["--results-dir", str(tmp_path / "res")]
    assert run_main("x", module.main, argv) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "\n" not in err
    assert not (tmp_path / "res").exists()


def test_a_run_dir_with_other_options_is_refused(table3_run, capsys):
    d, argv = table3_run
    other = [a if a != "2" or argv[i - 1] != "--epochs" else "3" for i, a in enumerate(argv)]
    assert run_main("table3", table3.main, other) == 2
    err = capsys.readouterr().err
    assert "holds a run with other options" in err and "train.epochs: 2 there, 3 asked" in err


def test_scripts_run_as_files():
    """`python experiments/x.py` (what the Makefile runs) finds the package; bad input exits 2."""
    r = subprocess.run([sys.executable, "experiments/sweep_b.py", "--seeds", "0"], cwd=REPO,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "--seeds" in r.stderr


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_targets_take_the_budget_variables():
    r = subprocess.run(["make", "-n", "--always-make", "table3", "figures", "sweep", "ham", "GRID=7", "EPOCHS=2",
                        "EPISODES=50", "PRETRAIN=40", "SEEDS=2", "SEQS=lstm", "B_VALUES=0.1 0.5", "RUNS=/tmp/r",
                        "RESULTS=/tmp/x"], cwd=REPO, capture_output=True, text=True, timeout=60)
    lines = [l for l in r.stdout.splitlines() if "experiments/" in l]
    assert len(lines) == 4, r.stdout + r.stderr
    budget = "--grid 7 --epochs 2 --episodes 50 --pretrain-sequences 40 --seeds 2"
    assert budget in lines[0] and "--seq lstm --out-dir /tmp/r/table3 --results-dir /tmp/x" in lines[0]
    assert "--runs-dir /tmp/r/table3 --results-dir /tmp/x" in lines[1]
    assert budget in lines[2] and "--b 0.1 0.5 --platform cpu --out-dir /tmp/r/sweep_b --pretrain-cache /tmp/r/table3/.pretrained" in lines[2]
    assert budget in lines[3] and "--out-dir /tmp/r/ham" in lines[3]


def test_gpu_steps_checks_every_step_before_it_installs_or_runs_anything(tmp_path):
    """experiments/gpu_steps.sh: a step without its limit, or an unknown one, exits 2 with one line
    naming it, before anything is installed or created (the heldout step included)."""
    script = str(Path(__file__).parents[1] / "experiments" / "gpu_steps.sh")
    out = tmp_path / "out"
    for steps, message in ((["heldout"], "step heldout: needs a limit in seconds, e.g. heldout:600"),
                           (["ycbtable", "ycbpar"], "step ycbpar: needs a limit in seconds, e.g. ycbpar:600"),
                           (["table", "nope:10"], "unknown step nope:10 (table, bench, table3, table3par, figures, "
                                                  "ham, heldout, sweep, train, ycbtable, ycb, ycbpar)")):
        p = subprocess.run(["bash", script, "--no-install", str(out), *steps], capture_output=True, text=True,
                           timeout=60)
        assert p.returncode == 2 and p.stderr.strip().splitlines() == [message], p.stderr
        assert not out.exists()
