"""`hapticjax bench`: the report's schema on a tiny case (numbers are measured by benchmarks, not here)."""

import json

import jax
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
