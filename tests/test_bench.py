"""`hapticjax bench`: the report's schema on a tiny case (numbers are measured by benchmarks, not here)."""

import json
import shutil

import jax
import numpy as np
import pytest

from hapticjax import bench, cli


def test_run_bench_report_schema(fixture_table):
    report = bench.run_bench(fixture_table, ("lstm",), (8,), ("episodes", "stream"), updates=1, repeats=1,
                             do_profile=True)
    for key in ("backend", "device", "devices", "versions", "results", "table_rollouts_per_s", "profile"):
        assert key in report
    assert report["backend"] == "cpu" and report["versions"]["jax"]
    assert [(r["seq"], r["rollout"], r["batch"]) for r in report["results"]] == [
        ("lstm", "episodes", 8), ("lstm", "stream", 8)]
    for r in report["results"]:
        assert r["train_episodes_per_s"] > 0 and r["rollout_episodes_per_s"] > 0 and r["compile_s"] > 0
    episodic, streamed = report["results"]
    assert episodic["episodes_per_call"] == 8          # one update of 8 episodes
    assert streamed["episodes_per_call"] > 8            # 8 slots x 44 steps hold several episodes each
    p = report["profile"][0]
    assert p["update_s"] > 0 and p["embedding_s"] > 0 and p["sequence_model_s"] > 0
    assert "lstm" in bench.format_bench(report)
    # which parameters, and how long their episodes were (check_counts, below)
    assert report["params"]["source"] == "untrained"
    for r in report["results"]:
        assert r["params"] == "untrained"
        check_counts(r)
    assert episodic["computed_glances_per_call"] == 8 * 10            # 8 episodes x N_max embedded glances
    # FLOPs: per computed glance, counted on loop-free programs. The epoch's own cost analysis counted each
    # of its loops' bodies once (one decision step of one update): ~1/10 of the episodic row's work, 1/44
    # of the stream row's, and every fraction of peak with it.
    from hapticjax.config import Config
    T, C = fixture_table.pressure.shape[-1], Config().model.conv_features
    conv_forward = 2 * 9 * C * (T * T + C * (T // 2) ** 2)          # the two 3 x 3 convolutions, forward only
    for r in report["results"]:
        per = r["flops_per_computed_glance"]
        assert per["embedding"] >= conv_forward and per["sequence_model"] > 0
        assert r["model_flops_per_call"] == pytest.approx(
            r["computed_glances_per_call"] * (per["embedding"] + per["sequence_model"]))
        assert r["fraction_of_peak"]["fp32"] == pytest.approx(
            r["model_flop_per_s"] / report["peak_flops"]["fp32"], abs=1e-5)
    assert streamed["computed_glances_per_call"] == 8 * 44            # 8 slots x 44 stream steps
    text = bench.format_bench(report)
    assert "params: untrained" in text and "glance steps/s" in text
    assert f"{episodic['mean_glances']:.2f}" in text and f"{streamed['glance_steps_per_s']:,.0f}" in text
    assert "model GFLOP/s" in text and f"{episodic['model_flop_per_s'] / 1e9:.2f}" in text


def test_a_batch_that_does_not_fit_is_reported_and_the_bench_goes_on(fixture_table, monkeypatch):
    """On the H100 the Transformer's stream batch 16384 needed 82 GiB: the whole bench died with
    RESOURCE_EXHAUSTED and wrote no report. Now that batch (and larger ones) is listed as skipped."""
    real = bench.bench_one
    def bench_one(table, seq, mode, batch, **kw):
        if batch >= 16:
            raise jax.errors.JaxRuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 82.01GiB")
        return real(table, seq, mode, batch, **kw)
    monkeypatch.setattr(bench, "bench_one", bench_one)
    seen = []
    report = bench.run_bench(fixture_table, ("lstm",), (32, 8, 16), ("episodes",), updates=1, repeats=1,
                             do_profile=False, progress=seen.append)
    assert [r["batch"] for r in report["results"]] == [8]
    assert [(r["batch"], r["error"].split(":")[0]) for r in report["skipped"]] == [
        (16, "out of device memory"), (32, "not run")]
    assert len(seen) == 3 and "out of device memory" in bench.format_bench(report)
    # the profile step too (it runs at the model's best episodic batch)
    def profile(*a, **k):
        raise jax.errors.JaxRuntimeError("INTERNAL: cuDNN failed: out of memory")
    monkeypatch.setattr(bench, "profile", profile)
    report = bench.run_bench(fixture_table, ("lstm",), (8, 16), ("episodes",), updates=1, repeats=1,
                             do_profile=True)
    assert report["profile"] == [] and report["skipped"][-1]["rollout"] == "profile"
    assert report["skipped"][-1]["batch"] == 8
    # any other runtime error is not swallowed
    monkeypatch.setattr(bench, "bench_one", lambda *a, **k: (_ for _ in ()).throw(jax.errors.JaxRuntimeError("INTERNAL: boom")))
    with pytest.raises(jax.errors.JaxRuntimeError, match="boom"):
        bench.run_bench(fixture_table, ("lstm",), (8,), ("episodes",), updates=1, repeats=1, do_profile=False)


@pytest.mark.parametrize("argv, message", [
    (["bench", "--seq", "gru"], "unknown sequence model"),
    (["bench", "--rollout", "compact"], "unknown rollout"),
    (["bench", "--batch", "0"], ">= 1"),
    (["bench", "--batch", "a,b"], "comma-separated"),
])
def test_bench_bad_input_exits_2(argv, message, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------ which parameters, how long the episodes


def check_counts(r):
    """A row's glance counts are the timed updates' own: glance steps = episodes x mean glances."""
    for key in ("params", "mean_glances", "glance_steps_per_call", "glance_steps_per_s", "computed_glances_per_call",
                "rollout_mean_glances", "rollout_glance_steps_per_s"):
        assert key in r, key
    assert 1.0 <= r["mean_glances"] <= 10.0 and 1.0 <= r["rollout_mean_glances"] <= 10.0   # forced 1st .. N_max
    assert r["glance_steps_per_call"] == pytest.approx(r["episodes_per_call"] * r["mean_glances"], rel=1e-4)
    assert r["glance_steps_per_s"] == pytest.approx(r["train_episodes_per_s"] * r["mean_glances"], rel=1e-3)
    assert r["glance_steps_per_s"] == pytest.approx(r["glance_steps_per_call"] / r["train_call_s"], rel=1e-3)
    # the counted glances are a part of what the compiled call embeds
    assert r["glance_steps_per_call"] <= r["computed_glances_per_call"]


def test_pretrained_params(fixture_table):
    # pre-training sequences of 1..2 glances (the default 1..8 unrolls the pre-training step 8 times)
    from hapticjax.config import Config, PretrainConfig
    report = bench.run_bench(fixture_table, ("lstm",), (8,), ("stream",), updates=1, repeats=1, do_profile=False,
                             params="pretrained", pretrain_sequences=40, base=Config(pretrain=PretrainConfig(max_len=2)))
    info = report["params"]
    assert info["source"] == "pretrained" and info["sequences_per_object"] == 40
    (pre,) = info["pretraining"]
    assert pre["seq"] == "lstm" and list(pre["heldout_accuracy_per_length"]) == ["1", "2"]
    (r,) = report["results"]
    assert r["params"] == "pretrained"
    check_counts(r)
    assert "params: pretrained (40 sequences per object" in bench.format_bench(report)
    with pytest.raises(ValueError, match="params"):
        bench.run_bench(fixture_table, ("lstm",), (8,), ("stream",), params="trained")


# tiny_run: conftest's session-wide tiny trained run (2 seeds), shared with test_replay.


def bench_json(argv, capsys):
    assert cli.main(argv) == 0
    return json.loads(capsys.readouterr().out)


FAST = ["--batch", "8", "--updates", "1", "--repeats", "1", "--table-grid", "0", "--no-profile"]


def test_params_run_dir(tiny_run, real_table, capsys):
    """`--params RUN_DIR` benches seed 0's final parameters with the run's own config, and says so."""
    from hapticjax import run
    from hapticjax.evaluate import make_evaluate
    from hapticjax.train import make_train

    ev = json.loads((tiny_run / "eval.json").read_text())
    report = bench_json(["bench", "--json", "--params", str(tiny_run), "--rollout", "stream", *FAST], capsys)
    info = report["params"]
    assert info["source"] == "run" and info["path"] == str(tiny_run.absolute())
    assert info["epoch"] == 2 and info["epochs"] == 2 and info["seed_index"] == 0 and info["seq"] == "lstm"
    seed0 = ev["final_epoch"]["seeds"][0]
    assert info["final_deterministic"] == {k: seed0[k] for k in ("accuracy", "avg_glances", "avg_reward")}
    assert info["final_stochastic"]["avg_glances"] == seed0["stochastic"]["avg_glances"]
    (r,) = report["results"]
    assert (r["seq"], r["rollout"], r["params"]) == ("lstm", "stream", "run")
    check_counts(r)
    text = bench.format_bench(report)
    assert f"params: run {tiny_run.absolute()} (epoch 2 of 2, seed index 0)" in text
    assert f"deterministic {100 * seed0['accuracy']:.1f} %, {seed0['avg_glances']:.2f} glances" in text

    # the parameters loaded are seed 0's of the last epoch: their evaluation is eval.json's final_epoch seed 0
    saved = run.open_run(tiny_run)
    params = run.final_params(saved, real_table, seed_index=0)
    config = saved.config
    k_eval = run.seed_keys(config)[2][0]
    evaluate = make_evaluate(config, real_table, make_train(config, real_table).model, config.train.final_eval_episodes)
    det = jax.device_get(jax.jit(evaluate)(params, jax.random.fold_in(k_eval, run.FINAL_EVAL_INDEX),
                                           jax.numpy.float32(config.env.b), real_table))["deterministic"]
    assert float(det["avg_glances"]) == pytest.approx(seed0["avg_glances"])
    assert float(det["accuracy"]) == pytest.approx(seed0["accuracy"])
    capsys.readouterr()
    other = run.final_params(saved, real_table, seed_index=1)
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(other)))
    assert "warning" not in capsys.readouterr().err   # the run's own table
    # another table than the run's (its table.json): the parameters load, with a warning naming both digests
    changed = real_table.replace(pose=real_table.pose * 1.0001)
    again = run.final_params(saved, changed, seed_index=0)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(again)))
    err = capsys.readouterr().err
    assert "warning" in err and json.loads((tiny_run / "table.json").read_text())["digest"] in err


def test_bad_run_dir_exits_2_with_one_line(tiny_run, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    fresh = tmp_path / "fresh"            # a run killed before its first checkpoint
    shutil.copytree(tiny_run, fresh, ignore=shutil.ignore_patterns("checkpoints"))
    other = tmp_path / "other"            # a checkpoint of another model than its config.json says
    shutil.copytree(tiny_run, other)
    cfg = json.loads((other / "config.json").read_text())
    cfg["model"]["hidden"] = 32
    (other / "config.json").write_text(json.dumps(cfg))
    for argv, message in [
        (["--params", str(tmp_path / "nothing")], "no such run directory"),
        (["--params", str(empty)], "no config.json"),
        (["--params", str(fresh)], "no checkpoint"),
        (["--params", str(tiny_run), "--seq", "transformer"], "trained with --seq lstm, not transformer"),
        (["--params", str(tiny_run), "--grid", "13"], "trained with --grid 7, not 13"),
        (["--params", str(other), "--rollout", "stream"], "does not match"),
        (["--params", str(tiny_run), "--pretrain-sequences", "40"], "needs --params pretrained"),
    ]:
        assert cli.main(["bench", "--json", *argv, *FAST]) == 2, argv
        captured = capsys.readouterr()
        assert message in captured.err and len(captured.err.strip().splitlines()) == 1, (argv, captured.err)
        assert captured.out == ""
