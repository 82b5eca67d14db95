"""`hapticjax bench`: the report's schema on a tiny case (numbers are measured by benchmarks, not here)."""

import json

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
