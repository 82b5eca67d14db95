"""`experiments/table3.py --merge`: one Table III from rows trained by separate invocations (the committed
GPU rows of experiments/results/robust/composite-heldout), with every row's config checked against the
table's and duplicates refused. Trains nothing."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from experiments import table3  # noqa: E402
from experiments.args import budget_config  # noqa: E402
from experiments.script import run_main  # noqa: E402

ROWS = REPO / "experiments" / "results" / "robust" / "composite-heldout"
ABLATION = REPO / "experiments" / "results" / "robust" / "ablations" / "lstm_n3_glance_grid0.json"


def merge(tmp_path, *files, extra=()):
    return run_main("table3", table3.main,
                    ["--merge", *map(str, files), "--results-dir", str(tmp_path), *extra])


# The committed rows of ROWS were made before advantage normalisation became the default (and record
# no config): they merge into a table of --no-adv-norm, and into none of today's defaults.
OLD = ("--no-adv-norm",)


def test_merge_joins_rows_in_the_papers_order_with_each_rows_command(tmp_path):
    files = [ROWS / "table3_lstm_dynamic_paper_preset.json", ROWS / "table3_transformer_n2.json",
             ROWS / "table3_lstm_dynamic.json", ROWS / "table3_lstm_n1.json"]
    assert merge(tmp_path, *files, extra=OLD) == 0
    rows = json.loads((tmp_path / "table3.json").read_text())
    assert [(r["seq"], r["n"], r["preset"]) for r in rows] == [
        ("lstm", 1, "default"), ("transformer", 2, "default"), ("lstm", None, "default"), ("lstm", None, "paper")]
    src = {f.name: json.loads(f.read_text())[0] for f in files}
    assert rows[0]["per_seed"] == src["table3_lstm_n1.json"]["per_seed"]          # the rows as they were run
    assert rows[0]["generated"] == src["table3_lstm_n1.json"]["generated"]        # with their own provenance
    md = (tmp_path / "table3.md").read_text()
    assert "| dynamic | lstm (paper preset) |" in md and "--preset paper" in md
    assert md.count("| 1 | lstm |") == 1 and "Rows joined by `--merge`" in md
    # the rows a full table has and the files did not give are named
    assert ("Not in this table (no row among the merged files): lstm N=2, lstm N=3, lstm N=4, transformer N=1, "
            "transformer N=3, transformer N=4, transformer dynamic") in md


@pytest.mark.parametrize("case, match", [
    ("twice", "is in both"),
    ("budget", "train.epochs = 200"),
    ("learner", "model.glance_grid = 0"),
    ("not_json", "cannot read it as JSON"),
])
def test_merge_refuses_what_would_make_a_false_table(tmp_path, capsys, case, match):
    row = ROWS / "table3_lstm_n1.json"
    bad = tmp_path / "bad.json"
    bad.write_text("not json")
    files, extra = {"twice": ([row, row], OLD), "budget": ([row], OLD + ("--epochs", "2")),
                    "learner": ([row, ABLATION], OLD), "not_json": ([bad], ())}[case]
    assert merge(tmp_path / "out", *files, extra=extra) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0], err
    assert not (tmp_path / "out" / "table3.md").exists()


def test_merge_checks_a_rows_recorded_config_before_its_command(tmp_path, capsys):
    """Rows written from now on carry their run's config; merge compares that, not the command."""
    import dataclasses

    row = json.loads((ROWS / "table3_lstm_n1.json").read_text())[0]
    right = budget_config(table3.build_parser().parse_args([]), seq="lstm", fixed_n=1)
    wrong = dataclasses.replace(right, model=dataclasses.replace(right.model, glance_grid=0))
    for name, config in (("right", right), ("wrong", wrong)):
        (tmp_path / f"{name}.json").write_text(json.dumps([dict(row, config=json.loads(config.to_json()))]))
    assert merge(tmp_path / "ok", tmp_path / "right.json") == 0
    assert merge(tmp_path / "bad", tmp_path / "wrong.json") == 2
    assert "model.glance_grid = 0" in capsys.readouterr().err


def test_a_row_without_config_keeps_the_defaults_of_its_day(tmp_path, capsys):
    """A row that records no config was made while advantage normalisation was off by default: read
    with today's defaults its command would claim it on, and it would join a table it does not belong to."""
    row = ROWS / "table3_lstm_n1.json"
    assert "config" not in json.loads(row.read_text())[0] and "--adv-norm" not in json.loads(row.read_text())[0]["generated"]["command"]
    assert merge(tmp_path / "today", row) == 2
    assert "train.adv_norm = False (this table's: True)" in capsys.readouterr().err
    assert merge(tmp_path / "old", row, extra=OLD) == 0


def test_a_sweep_merges_results_written_before_the_newer_learner_options():
    """The committed held-out sweep's parts (sweep_b.json files and a table3.json, written before
    sigma_final and mixture_temp_final existed) still merge: a budget lacking an option was made with
    its off value (experiments.args.BUDGET_KEYS_ADDED). The merge refused them once those options joined
    budget_meta."""
    from experiments import sweep_merge

    d = REPO / "experiments/results/robust/composite-heldout/adv_norm_cpu"
    out = sweep_merge.merge([str(d / f) for f in ("sweep_b005_01_adv_norm.json", "table3_lstm_adv_norm.json",
                                                  "sweep_b05_075_095_adv_norm.json")], lambda budget, b: {})
    assert sorted(r["b"] for r in out["rows"]) == [0.05, 0.1, 0.25, 0.5, 0.75, 0.95]
