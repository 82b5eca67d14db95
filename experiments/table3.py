"""Table III (paper Sec. IV-E, V): fixed N in {1, 2, 3, 4} and dynamic exploration, LSTM and Transformer.

One `run_training` per (sequence model, mode) with all seeds vmapped in it; run directories
`<out-dir>/<seq>-<mode>` (mode n1..n4 or dynamic) are kept, so `figures.py` reads their metrics.jsonl and
checkpoints, and a rerun skips complete runs and resumes interrupted ones. Reported: the FINAL epoch's
deterministic policy (eval.json's final_epoch), mean and sample sd over seeds, next to the paper's
numbers and the analytic bounds of `hapticjax.optimal`. Writes <results-dir>/table3.md and table3.json.

  python experiments/table3.py                       # the paper's budget (GPU advised)
  python experiments/table3.py --grid 7 --epochs 2 --episodes 50 --pretrain-sequences 40 --seeds 2
  python experiments/table3.py --merge A/table3.json B/table3.json   # one table from rows run apart

`--merge` trains nothing and needs no run directories: it joins the rows of table3.json files written by
separate invocations (e.g. one GPU process per row) into one table, after checking that every row was
made with this invocation's budget (its recorded command is parsed with this parser) and that no row
appears twice. A row run with `--preset paper` is its own row ("lstm (paper preset)").
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.args import (  # noqa: E402
    Parser, RESULTS_DIR, add_budget_args, balancing_factor, budget_config, budget_meta, parse_mode, positive_int,
    writable_dir)
from experiments.provenance import describe_machine, provenance  # noqa: E402
from experiments.report import describe_budget, final_row, pct, pm, row_line, runs_section, seed_cells, write_json  # noqa: E402
from experiments.rundirs import run_dir_of, train_or_collect  # noqa: E402
from experiments.script import ExperimentError, run_main, use_all_cpu_cores  # noqa: E402
from experiments.snapshots import snapshot_epochs, snapshotter  # noqa: E402

SCRIPT = "table3"
SEQS = ("lstm", "transformer")
MODES = ("1", "2", "3", "4", "dynamic")
FIG7_EPOCHS = (10, 20, 50, 100, 200)

# The paper's Table III (accuracy, avg N, avg reward; rewards of fixed-N models are not given).
PAPER = {
    ("lstm", 1): (0.3639, 1, None), ("transformer", 1): (0.3728, 1, None),
    ("lstm", 2): (0.5915, 2, None), ("transformer", 2): (0.5799, 2, None),
    ("lstm", 3): (0.8402, 3, None), ("transformer", 3): (0.8461, 3, None),
    ("lstm", 4): (1.0, 4, None), ("transformer", 4): (1.0, 4, None),
    ("lstm", None): (1.0, 2.74, 0.862), ("transformer", None): (1.0, 2.65, 0.865),
}
PAPER_OPTIMAL = (1.0, 2.54, 0.873)
# Issue 4's targets for the dynamic policies (composite set, b = 1/4, N_max = 10).
TARGET_GLANCES, TARGET_REWARD = 2.58, 0.870


def build_parser() -> Parser:
    p = Parser(prog="experiments/table3.py", description=__doc__.splitlines()[0])
    p.add_argument("--seq", nargs="+", choices=SEQS, default=list(SEQS), help="sequence models (default both)")
    p.add_argument("--modes", nargs="+", type=parse_mode, default=list(MODES),
                   help="fixed numbers of glances and/or 'dynamic' (default 1 2 3 4 dynamic)")
    add_budget_args(p)
    p.add_argument("--b", type=balancing_factor, default=0.25)
    p.add_argument("--checkpoint-every", type=positive_int, default=10)
    p.add_argument("--snapshot-epochs", nargs="*", type=positive_int, default=list(FIG7_EPOCHS),
                   help="epochs whose checkpoints the dynamic runs keep for Fig. 7 (the last is always kept)")
    p.add_argument("--out-dir", default="runs/table3", help="run directories (kept)")
    p.add_argument("--results-dir", default=str(RESULTS_DIR))
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--no-train", action="store_true",
                   help="train nothing: tabulate the complete runs, list the others as not run (e.g. runs "
                        "trained on another machine, or while some are still training)")
    p.add_argument("--merge", nargs="+", default=None, metavar="TABLE3_JSON",
                   help="train nothing: join the rows of these table3.json files into one table (see above)")
    return p


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def config_difference(theirs, ours) -> str | None:
    """The first field (part.name = theirs vs ours) in which two run configs differ, or None."""
    a, b = _flat(json.loads(theirs.to_json())), _flat(json.loads(ours.to_json()))
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            return f"{k} = {a.get(k)!r} (this table's: {b.get(k)!r})"
    return None


def row_preset(row: dict) -> str:
    """The preset a row was run with: recorded, or (rows written before it was) read off its command."""
    if "preset" in row:
        return row["preset"]
    argv = shlex.split(row["generated"]["command"])
    return argv[argv.index("--preset") + 1] if "--preset" in argv[:-1] else "default"


# Defaults that changed after rows began to record their config (2026-12-17): a row without one was
# made before, so an option its command did not pass had the old default (adv_norm: off until then).
ROWS_WITHOUT_CONFIG_DEFAULTS = {"adv_norm": False, "mixture_temp_final": 1.0}


def merged_rows(args) -> list[dict]:
    """The rows of args.merge, each checked against this invocation's budget; ExperimentError names the
    file of a row made with another budget, a duplicate, or a file that is not a table3.json."""
    import dataclasses
    from hapticjax.config import Config

    seen, rows = {}, []
    for path in args.merge:
        try:
            got = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise ExperimentError(f"--merge {path}: cannot read it as JSON ({e})") from None
        if not isinstance(got, list) or not all(isinstance(r, dict) and "generated" in r for r in got):
            raise ExperimentError(f"--merge {path}: not a table3.json (a list of rows with their command)")
        for row in got:
            argv = shlex.split(row["generated"]["command"])
            script = next((i for i, a in enumerate(argv) if a.endswith("table3.py")), None)
            if script is None:
                raise ExperimentError(f"--merge {path}: its command is not a table3.py command")
            theirs = build_parser().parse_args(argv[script + 1:])
            row = dict(row, preset=row_preset(row))
            # the run's whole config (budget and learner) against the one this invocation would train
            fixed = row["n"] or 0
            ours = budget_config(argparse.Namespace(**{**vars(args), "preset": row["preset"]}), seq=row["seq"],
                                 fixed_n=fixed, b=args.b, checkpoint_every=10)
            if "config" in row:      # the run's own config.json, recorded with the row
                made = dataclasses.replace(Config.from_dict(row["config"]), checkpoint_every=10)
            else:                    # rows written before that: rebuilt from their command, with the
                # defaults of their day where a default changed since (ROWS_WITHOUT_CONFIG_DEFAULTS)
                theirs = argparse.Namespace(**{**vars(theirs), **{k: v for k, v in ROWS_WITHOUT_CONFIG_DEFAULTS.items()
                                                                  if getattr(theirs, k) is None}})
                made = budget_config(theirs, seq=row["seq"], fixed_n=fixed, b=theirs.b, checkpoint_every=10)
            diff = config_difference(made, ours)
            if diff:
                raise ExperimentError(f"--merge {path}: its {row['seq']} {row['mode']} row was made with {diff}; "
                                      "pass the options it was made with")
            key = (row["seq"], row["mode"], row["n"], row["preset"])
            if key in seen:
                raise ExperimentError(f"--merge: the row {row_name(row)} is in both {seen[key]} and {path}")
            seen[key] = path
            rows.append(row)
    return rows


def make_configs(args) -> list:
    return [budget_config(args, seq=seq, fixed_n=0 if mode == "dynamic" else int(mode), b=args.b,
                          checkpoint_every=args.checkpoint_every)
            for seq in args.seq for mode in args.modes]


def bounds(summary: dict, fixed: int) -> dict:
    """The analytic bound of a row: best achievable accuracy with exactly N glances (and the reward it
    earns, N penalties included), or the reward-optimal dynamic policy."""
    if fixed:
        acc = summary["fixed_n_accuracy"].get(str(fixed), 1.0)
        return dict(accuracy=acc, avg_glances=float(fixed), avg_reward=2.0 * acc - 1.0 + fixed * summary["penalty"])
    rp = summary["reward_policy"]
    return dict(accuracy=rp["accuracy"], avg_glances=rp["expected_glances"], avg_reward=summary["expected_reward"])


def target(row: dict, config) -> dict | None:
    """Issue 4's targets: fixed N reaches the bound's accuracy; dynamic: 100 %, <= 2.58 glances,
    reward >= 0.870 (those for the paper's setting only)."""
    acc, glances, reward = row["accuracy"]["mean"], row["avg_glances"]["mean"], row["avg_reward"]["mean"]
    if row["mode"] == "fixed":
        need = row["bound"]["accuracy"]
        missed = [] if acc >= need - 1e-9 else [f"accuracy {pct(acc)} < {pct(need)} by {100 * (need - acc):.1f} pp"]
        return dict(text=f"accuracy >= {pct(need)}", met=not missed, missed=missed)
    e = config.env
    if not (e.objects == "composite" and e.b == 0.25 and e.n_max == 10):
        return None
    missed = []
    if acc < 1.0 - 1e-9:
        missed.append(f"accuracy {pct(acc)} < 100 % by {100 * (1 - acc):.1f} pp")
    if glances > TARGET_GLANCES:
        missed.append(f"glances {glances:.3f} > {TARGET_GLANCES} by {glances - TARGET_GLANCES:.3f}")
    if reward < TARGET_REWARD:
        missed.append(f"reward {reward:.3f} < {TARGET_REWARD} by {TARGET_REWARD - reward:.3f}")
    return dict(text=f"100 %, <= {TARGET_GLANCES} glances, reward >= {TARGET_REWARD}", met=not missed, missed=missed)


def row_label(r: dict) -> str:
    """'lstm', or 'lstm (paper preset)' for a row run with a preset other than the default."""
    return r["seq"] + ("" if r.get("preset", "default") == "default" else f" ({r['preset']} preset)")


def row_name(r: dict) -> str:
    return f"{row_label(r)} {r['mode']}{'' if r['n'] is None else ' N=' + str(r['n'])}"


def _fmt_acc(x):
    return "-" if x is None else f"{100 * x:.2f} %"


def _fmt_num(x, digits=2):
    return "-" if x is None else f"{x:.{digits}f}"


def markdown(rows: list[dict], meta: dict) -> str:
    b = meta["budget"]
    lines = [
        "# Table III: fixed N vs dynamic exploration",
        "",
        f"Generated by `{meta['command']}` on {describe_machine(meta['machine'])}, {meta['date']}.",
        "",
        f"Budget: {describe_budget(b)}, b = {b['b']}; all seeds of a row vmapped in one run.",
        "",
        "Ours: the deterministic policy of the **final** epoch, evaluated on every object, mean ± sample sd over "
        "seeds. Bound: for fixed N the best accuracy any policy reaches with exactly N glances (the reward it "
        "earns, N glance penalties included); for dynamic the reward-optimal policy (Bellman, `hapticjax optimal`). "
        "The paper reports its best epochs and no rewards for fixed N.",
        "",
        "| N | model | accuracy | paper | bound | avg N | paper | bound | avg reward | paper | bound | target |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        paper, bound, t = r["paper"], r["bound"], r["target"]
        tt = "-" if t is None else ("met" if t["met"] else "missed: " + "; ".join(t["missed"]))
        lines.append(
            f"| {r['n'] if r['mode'] == 'fixed' else 'dynamic'} | {row_label(r)} "
            f"| {pm(r['accuracy'], 100, 2, ' %')} | {_fmt_acc(paper['accuracy'])} | {_fmt_acc(bound['accuracy'])} "
            f"| {pm(r['avg_glances'])} | {_fmt_num(paper['avg_glances'])} | {_fmt_num(bound['avg_glances'], 3)} "
            f"| {pm(r['avg_reward'], digits=3)} | {_fmt_num(paper['avg_reward'], 3)} | {_fmt_num(bound['avg_reward'], 3)} "
            f"| {tt} |")
    opt = meta["optimal"]
    pa, pg, pr = PAPER_OPTIMAL if meta["paper_setting"] else (None,) * 3
    lines.append(f"| dynamic | optimal | {_fmt_acc(opt['accuracy'])} | {_fmt_acc(pa)} | | "
                 f"{opt['avg_glances']:.3f} | {_fmt_num(pg)} | | {opt['avg_reward']:.3f} | {_fmt_num(pr, 3)} | | |")
    lines += ["", "Per seed (final epoch, deterministic): accuracy / avg N / avg reward", ""]
    for r in rows:
        lines.append(f"- {row_name(r)}: {seed_cells(r['per_seed'])}")
    if meta.get("merged"):
        lines += ["", "Rows joined by `--merge`; the command that made each:", ""]
        lines += [f"- {row_name(r)}: `{r['generated']['command']}` on {describe_machine(r['generated']['machine'])}, "
                  f"{r['generated']['date']}" for r in rows]
    if meta.get("not_merged"):
        lines += ["", "Not in this table (no row among the merged files): " + ", ".join(meta["not_merged"])]
    lines += runs_section(rows, meta.get("missing"), "Runs (directory: how it was produced):")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    configs = make_configs(args)          # bad options fail here, before anything is written
    snaps = snapshot_epochs(args.snapshot_epochs, args.epochs, args.checkpoint_every)
    from hapticjax import optimal
    from hapticjax.table import load_or_build_table
    from hapticjax.world.objects import load_object_set

    objects = load_object_set(args.objects)
    if objects.kind != "composite":
        raise ExperimentError("--objects: Table III needs an object set of feature tuples (composite or PATH.json)")
    out_dir = writable_dir(args.out_dir, "--out-dir")
    results = writable_dir(args.results_dir, "--results-dir")
    summary = optimal.optimal_summary(objects, b=args.b, n_max=args.n_max)
    meta = dict(provenance(SCRIPT, argv), budget=dict(budget_meta(args, configs[0]), b=args.b))
    meta["optimal"] = bounds(summary, 0)
    # the paper's numbers belong to its setting only (composite set, b = 1/4, N_max = 10)
    meta["paper_setting"] = args.objects == "composite" and args.b == 0.25 and args.n_max == 10

    t0 = time.perf_counter()
    rows, missing = [], []
    if args.merge:
        rows = merged_rows(args)
        meta["merged"] = list(args.merge)
        have = {(r["seq"], r["n"]) for r in rows if r["preset"] == (args.preset or "default")}
        meta["not_merged"] = [f"{seq} {'dynamic' if m == 'dynamic' else 'N=' + m}" for seq in args.seq
                              for m in args.modes if (seq, None if m == "dynamic" else int(m)) not in have]
        configs = []
    else:
        table = load_or_build_table(objects, args.grid, progress=not args.quiet)
    for config in configs:
        fixed = config.env.fixed_n
        run_dir = run_dir_of(out_dir, config)
        on_epoch = None if fixed else snapshotter(run_dir, snaps)
        t_run = time.perf_counter()
        got = train_or_collect(config, run_dir, no_train=args.no_train, missing=missing, table=table,
                               script=SCRIPT, argv=argv, progress=not args.quiet, on_epoch=on_epoch)
        if got is None:
            continue
        report, status = got
        row = final_row(report, config, run_dir)
        acc, glances, reward = (PAPER.get((config.model.seq, fixed or None), (None,) * 3)
                                if meta["paper_setting"] else (None,) * 3)
        row["paper"] = dict(accuracy=acc, avg_glances=glances, avg_reward=reward)
        row["bound"] = bounds(summary, fixed)
        row["target"] = target(row, config)
        row["preset"] = args.preset or "default"
        row["config"] = json.loads(config.to_json())
        rows.append(row)
        print(row_line(row, status, time.perf_counter() - t_run), flush=True)
    meta["wall_s"] = round(time.perf_counter() - t0, 1)
    # The paper's order: N = 1..4 then dynamic, LSTM before Transformer within each.
    rows.sort(key=lambda r: (r["n"] if r["n"] is not None else float("inf"), r.get("preset", "default") != "default",
                             SEQS.index(r["seq"])))
    for row in rows:
        row.setdefault("generated", {k: meta[k] for k in ("command", "machine", "date")})
    meta["missing"] = missing
    write_json(results / "table3.json", rows)
    (results / "table3.md").write_text(markdown(rows, meta))
    print(f"wrote {results / 'table3.md'} and {results / 'table3.json'} ({meta['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    use_all_cpu_cores()
    sys.exit(run_main("table3", main, None))
