"""One b-sweep from rows run apart: `experiments/sweep_b.py --merge FILE...`.

A sweep of six b values x 5 seeds can be run as several invocations (other b lists, other machines),
and its b = 0.25 row is the same training as Table III's dynamic row (the same config, seeds and
pre-training). `merge` joins the rows of sweep_b.json files, and the dynamic rows of table3.json files
(seq and preset matching), into one sweep result after checking that every source was made with the same
budget and learner options except b (the recorded budget of a sweep; a Table III row's own config.json,
described the same way), that no b appears twice, and that the rows were evaluated alike. Each row keeps
where it came from (file, command, machine, date, times), so the merged file says what ran where.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from experiments.args import BUDGET_KEYS_ADDED, budget_meta
from experiments.rundirs import config_diff
from experiments.script import ExperimentError

# Budget keys that differ between the parts of one sweep by construction.
PER_PART = ("b", "runs", "share_pretrain")


def _comparable(budget: dict) -> dict:
    """The budget less its per-part keys, the learner options added since it was written filled with
    the values it was made with (BUDGET_KEYS_ADDED)."""
    return {k: v for k, v in {**BUDGET_KEYS_ADDED, **budget}.items() if k not in PER_PART}


def _read(path: str):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ExperimentError(f"--merge {path}: cannot read it as JSON ({e})") from None


def table3_budget(row: dict) -> tuple[dict, object]:
    """(A Table III row's budget as a sweep records it (budget_meta of the row's own config), the config)."""
    from hapticjax.config import Config

    config = Config.from_dict(row["config"])
    ns = argparse.Namespace(objects=config.env.objects, grid=config.env.grid, epochs=config.train.epochs,
                            episodes=config.train.episodes, pretrain_sequences=config.pretrain.sequences_per_object,
                            seeds=config.seeds, seed=config.seed, n_max=config.env.n_max,
                            preset=row.get("preset", "default"))
    return dict(budget_meta(ns, config), seq=config.model.seq), config


def table3_sweep_row(row: dict, config) -> dict:
    """A Table III dynamic row in the sweep's row format (no training curve: table3.json keeps none)."""
    b = float(config.env.b)
    return dict(b=b, penalty=-2.0 * b / config.env.n_max, seeds=row["seeds"],
                accuracy=row["accuracy"], avg_glances=row["avg_glances"], avg_reward=row["avg_reward"],
                per_seed=row["per_seed"], stochastic=row["stochastic"],
                training_curve=None, loss_finite=None)


def merge(paths, optimum_at, seq: str = "lstm", preset: str = "default") -> dict:
    """The merged sweep of `seq` and `preset` (sweep_b.json's format, plus `sources` and each row's
    `source` index); a table3.json gives its dynamic rows of that model and preset.
    `optimum_at(budget, b)` -> a row's optimum dict (objects and n_max from the budget), recomputed for
    every row."""
    parts, rows, reference = [], [], None
    for path in paths:
        got = _read(path)
        if isinstance(got, dict) and "rows" in got and "budget" in got:       # a sweep_b.json
            budget = got["budget"]
            if budget.get("seq") != seq:
                raise ExperimentError(f"--merge {path}: a sweep of the {budget.get('seq')} model, not {seq} (--seq)")
            found = [dict(r) for r in got["rows"]]
            source = dict(path=str(path), kind="sweep_b", command=got.get("command"), machine=got.get("machine"),
                          date=got.get("date"), timing=got.get("timing"))
        elif isinstance(got, list) and all(isinstance(r, dict) and "generated" in r for r in got):  # table3.json
            dynamic = [r for r in got if r.get("mode") == "dynamic" and r.get("seq") == seq
                       and r.get("preset", "default") == preset and "config" in r]
            if not dynamic:
                raise ExperimentError(f"--merge {path}: a table3.json without a {seq} dynamic row ({preset} preset) "
                                      "recorded with its config")
            found, budget = [], None
            for r in dynamic:
                b3, config = table3_budget(r)
                if budget is not None and _comparable(b3) != _comparable(budget):
                    raise ExperimentError(f"--merge {path}: its dynamic rows were made with different options")
                budget = b3
                found.append(table3_sweep_row(r, config))
            budget = dict(budget, b=[r["b"] for r in found])
            source = dict(path=str(path), kind="table3", command=dynamic[0]["generated"]["command"],
                          machine=dynamic[0]["generated"].get("machine"), date=dynamic[0]["generated"].get("date"),
                          timing=[r.get("provenance") for r in dynamic])
        else:
            raise ExperimentError(f"--merge {path}: neither a sweep_b.json nor a table3.json")
        if reference is None:
            reference = (path, budget)
        else:
            diff = config_diff(_comparable(budget), _comparable(reference[1]))
            if diff:
                raise ExperimentError(f"--merge {path}: made with other options than {reference[0]} "
                                      f"({'; '.join(diff)})")
        for r in found:
            if any(abs(r["b"] - q["b"]) < 1e-9 for q in rows):
                raise ExperimentError(f"--merge: b = {r['b']} is in two of the files (the second: {path})")
            rows.append(dict(r, source=len(parts), optimum=optimum_at(budget, r["b"])))
        parts.append(source)
    if reference is None:
        raise ExperimentError("--merge: no files")
    rows.sort(key=lambda r: r["b"])
    budget = dict(_comparable(reference[1]), b=[r["b"] for r in rows], runs=sum(r["seeds"] for r in rows))
    train = [p["timing"].get("train_total_s") for p in parts if isinstance(p["timing"], dict)]
    return dict(budget=budget, rows=rows, sources=parts,
                timing=dict(note="the sources' own times, each on its machine (sources[i].timing); not one run",
                            train_total_s_of_sweep_sources=round(sum(t for t in train if t is not None), 2)))


def summary_line(row: dict) -> str:
    opt = row["optimum"]
    per = ", ".join(f"{g:.3f}" for g in row["per_seed"]["avg_glances"])
    return (f"b = {row['b']:<5} acc {100 * row['accuracy']['mean']:.1f} %  glances {per} "
            f"(opt {opt['avg_glances']:.3f})  reward {row['avg_reward']['mean']:.4f} (opt {opt['avg_reward']:.4f})")

