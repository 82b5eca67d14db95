"""The experiments' results as numbers and words: statistics over seeds, a run's final epoch as a table
row, the budget and the runs behind a table in markdown, and the JSON files they are written to.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path
from typing import Sequence

from experiments.provenance import describe_machine
from experiments.rundirs import run_provenance


def mean_sd(values: Sequence[float]) -> dict:
    """{"mean", "sd"} over seeds; sd is the sample standard deviation (ddof 1), 0 for a single seed."""
    vals = [float(v) for v in values]
    if not vals:
        raise ValueError("mean_sd of no values")
    return dict(mean=statistics.fmean(vals), sd=statistics.stdev(vals) if len(vals) > 1 else 0.0)


def pct(x: float, digits: int = 1) -> str:
    return f"{100.0 * x:.{digits}f} %"


def pm(stat: dict, scale: float = 1.0, digits: int = 2, unit: str = "") -> str:
    return f"{scale * stat['mean']:.{digits}f} ± {scale * stat['sd']:.{digits}f}{unit}"


def final_row(report: dict, config, run_dir: str | Path) -> dict:
    """The final epoch's deterministic results of one run as a Table III row (mean and sd over seeds),
    with its stochastic policy's beside them (`stochastic`, `per_seed_stochastic`)."""
    final = report["final_epoch"]
    seeds = final["seeds"]
    fixed = config.env.fixed_n
    keys = ("accuracy", "avg_glances", "avg_reward")
    per_seed = {k: [s[k] for s in seeds] for k in keys}
    per_seed_stochastic = {k: [s["stochastic"][k] for s in seeds] for k in keys}
    names = list(final["per_object"])
    return dict(
        seq=config.model.seq, mode="fixed" if fixed else "dynamic", n=fixed or None, seeds=len(seeds),
        accuracy=mean_sd(per_seed["accuracy"]), avg_glances=mean_sd(per_seed["avg_glances"]),
        avg_reward=mean_sd(per_seed["avg_reward"]),
        per_seed=per_seed,
        stochastic={k: mean_sd(v) for k, v in per_seed_stochastic.items()}, per_seed_stochastic=per_seed_stochastic,
        per_object={n: dict(accuracy=mean_sd([s["per_object"][n]["accuracy"] for s in seeds]),
                            glances=mean_sd([s["per_object"][n]["glances"] for s in seeds])) for n in names},
        epoch=config.train.epochs, run_dir=str(run_dir), provenance=run_provenance(run_dir))


def seed_cells(per_seed: dict) -> str:
    """"acc % / glances / reward" of every seed, comma-separated: the tables' per-seed lines."""
    return ", ".join(f"{100 * a:.1f} % / {g:.2f} / {w:.3f}"
                     for a, g, w in zip(per_seed["accuracy"], per_seed["avg_glances"], per_seed["avg_reward"]))


def row_line(row: dict, status: str, seconds: float | None = None, reward: bool = True) -> str:
    """The one line a script prints when a row's run is done (or skipped): model, mode, N, status,
    accuracy, glances[, reward] and the seconds it took."""
    line = (f"{row['seq']:<12} {row['mode']:<8} {'' if row['n'] is None else row['n']!s:>2} {status:<8} "
            f"acc {pm(row['accuracy'], 100, 1, ' %')}  N {pm(row['avg_glances'])}")
    if reward:
        line += f"  R {pm(row['avg_reward'], digits=3)}"
    return line + ("" if seconds is None else f"  ({seconds:.0f} s)")


def run_lines(rows: Sequence[dict]) -> list[str]:
    """Markdown bullets, one per row's run directory: every invocation that trained it (status, date,
    machine, wall time), so a table assembled from runs made on different machines says which was where."""
    lines = []
    for r in rows:
        how = "; ".join(f"{h['status']} {h['date']} on {describe_machine(h['machine'])} in {h['wall_s']:.0f} s"
                        for h in r["provenance"]) or "no provenance.json"
        lines.append(f"- `{r['run_dir']}`: {how}")
    return lines


def runs_section(rows: Sequence[dict], missing: Sequence[str], heading: str) -> list[str]:
    """A table's closing markdown lines: `heading`, the run_lines of its rows, and the run directories
    not complete yet (--no-train), if any."""
    lines = ["", heading, ""] + run_lines(rows)
    if missing:
        lines += ["", "Not run yet (no complete run directory): " + ", ".join(f"`{m}`" for m in missing)]
    return lines


def describe_budget(b: dict) -> str:
    """args.budget_meta's record in words."""
    return (f"{b['objects']} objects, grid {b['grid']}, pre-training {b['pretrain_sequences']} sequences per object "
            f"(lengths 1..{b['pretrain_max_len']}), {b['epochs']} epochs x {b['episodes']} episodes "
            f"(batch {b['batch_size']}), N_max = {b['n_max']}, {b['seeds']} seeds (from {b['seed']})"
            + _describe_exploration(b))


def _describe_exploration(b: dict) -> str:
    """The glance exploration options of a budget that differ from the paper's (absent: none)."""
    parts = []
    if b.get("sigma_min"):
        parts.append(f"sigma floor = {b['sigma_min']}")
    if b.get("glance_entropy_coef"):
        parts.append(f"glance entropy bonus = {b['glance_entropy_coef']} (up to sigma {b['glance_entropy_cap']})")
    if b.get("state_sigma"):
        parts.append("state-dependent sigma")
    if b.get("reg_final", 1) != 1:
        parts.append(f"exploration bonuses annealed to {b['reg_final']}")
    if b.get("sigma_final"):
        parts.append(f"glance sigma capped, falling to {b['sigma_final']}")
    if b.get("mixture_temp_final", 1) != 1:
        parts.append(f"training's mixture component drawn at a temperature falling to {b['mixture_temp_final']}")
    return "".join(f", {p}" for p in parts)


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2) + "\n")
