"""The YCB experiment (issue 14): learned policies on a mesh object set against baselines from its table.

A mesh set has no analytic optimum, so the learned policies (LSTM and Transformer, fixed N and dynamic,
all seeds vmapped per run as in Table III) are compared with what the same glance table allows
(`hapticjax.baselines`): random glance cells with a fixed N and the Bayes posterior's guess (an upper
bound for a classifier fed random glances), and the Bayes-greedy oracle that knows the table (the
reference to approach). The env's observation noise and random shift are on for mesh sets
(EnvConfig), so every evaluation runs `--final-eval-episodes` noisy episodes per object and its numbers
come with their standard error. Reported: the FINAL epoch's deterministic policy, mean and sample sd
over seeds (every seed listed). Writes <results-dir>/ycb.md and ycb.json; run directories
`<out-dir>/<seq>-<mode>` are kept, a rerun skips complete runs and resumes interrupted ones.

  python experiments/ycb.py                             # the default YCB set, grid 31 (x 31 x 9), paper budget
  python experiments/ycb.py --objects ycb:007_tuna_fish_can,013_apple --grid 4,4,2 --epochs 2 \\
      --episodes 50 --pretrain-sequences 40 --seeds 2 --seq lstm --modes 1 dynamic
  python experiments/ycb.py --no-train                  # tabulate the complete runs (and the baselines)
  python experiments/ycb.py --merge A/ycb.json B/ycb.json   # one table from rows run apart

`--merge` trains nothing and loads no object set or table: it joins the rows of ycb.json files written
by separate invocations (e.g. the LSTM rows on a CPU, the Transformer's on a GPU) into one table, after
checking that every file was made with this invocation's budget, on the same table (its digest) and
with the same baselines, and that no row appears twice; rows outside --seq x --modes are left out (and
said), each row keeps the record of the machine that ran it.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.args import (  # noqa: E402
    BUDGET_KEYS_ADDED, Parser, RESULTS_DIR, add_budget_args, balancing_factor, budget_config, budget_meta, parse_mode, positive_int,
    writable_dir)
from experiments.provenance import describe_machine, provenance  # noqa: E402
from experiments.report import describe_budget, final_row, pm, row_line, runs_section, seed_cells, write_json  # noqa: E402
from experiments.rundirs import run_dir_of, train_or_collect  # noqa: E402
from experiments.script import ExperimentError, run_main, use_all_cpu_cores  # noqa: E402

SCRIPT = "ycb"
SEQS = ("lstm", "transformer")
MODES = ("1", "2", "3", "4", "dynamic")
RANDOM_NS = (1, 2, 3, 4, 5, 6)


def build_parser() -> Parser:
    p = Parser(prog="experiments/ycb.py", description=__doc__.splitlines()[0])
    p.add_argument("--seq", nargs="+", choices=SEQS, default=list(SEQS), help="sequence models (default both)")
    p.add_argument("--modes", nargs="+", type=parse_mode, default=list(MODES),
                   help="fixed numbers of glances and/or 'dynamic' (default 1 2 3 4 dynamic)")
    add_budget_args(p, objects="ycb", grid=31)
    p.add_argument("--b", type=balancing_factor, default=0.25)
    p.add_argument("--checkpoint-every", type=positive_int, default=10)
    p.add_argument("--baseline-episodes", type=positive_int, default=200,
                   help="noisy episodes per object of each baseline (default 200)")
    p.add_argument("--random-n", nargs="+", type=positive_int, default=list(RANDOM_NS),
                   help="glance counts of the random baseline (default 1..6)")
    p.add_argument("--out-dir", default="runs/ycb", help="run directories (kept)")
    p.add_argument("--results-dir", default=str(RESULTS_DIR))
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--no-train", action="store_true",
                   help="train nothing: tabulate the complete runs with the baselines, list the others as not run")
    p.add_argument("--merge", nargs="+", default=None, metavar="YCB_JSON",
                   help="train nothing, build no table: join the rows of these ycb.json files into one table "
                        "(see above)")
    return p


ENGINES = {"mjx": "MJX", "c": "C MuJoCo (the CPU build, docs/ycb.md)"}


def _first_difference(theirs: dict, ours: dict) -> str | None:
    for k in sorted(set(theirs) | set(ours)):
        if theirs.get(k) != ours.get(k):
            return f"{k} = {theirs.get(k)!r} (this invocation's: {ours.get(k)!r})"
    return None


def _mode(row: dict) -> str:
    """A row's mode as --modes names it: 'dynamic' or N."""
    return "dynamic" if row["n"] is None else str(row["n"])


def merged(paths: list[str], budget: dict, wanted: set) -> tuple[list[dict], dict, list[dict], list[str]]:
    """(rows, the first file's ycb.json, [{file, command}], rows left out) of `--merge`: the files' rows
    whose (model, mode) is in `wanted` (--seq x --modes). ExperimentError names the file that is not a
    ycb.json, was made with another budget, names no table digest or another table than the first
    file's, has other baselines, or repeats a row."""
    ours = json.loads(json.dumps(budget))   # as a file holds it (tuples as lists)
    rows, seen, sources, left, ref = [], {}, [], [], None
    for path in paths:
        try:
            got = json.loads(Path(path).read_text())
        except (OSError, ValueError) as e:
            raise ExperimentError(f"--merge {path}: cannot read it as JSON ({e})") from None
        if not (isinstance(got, dict) and {"meta", "rows", "baselines", "baseline_summary"} <= set(got)):
            raise ExperimentError(f"--merge {path}: not a ycb.json (meta, rows, baselines)")
        # a file written before a learner option was recorded was made with its old default
        diff = _first_difference({**BUDGET_KEYS_ADDED, **got["meta"].get("budget", {})}, ours)
        if diff:
            raise ExperimentError(f"--merge {path}: made with {diff}; pass the options it was made with")
        digest = (got["meta"].get("table") or {}).get("digest")
        if digest is None:
            raise ExperimentError(f"--merge {path}: it names no table digest (written before 2026-12-21), so "
                                  "its rows cannot be checked to share a table; tabulate its runs with --no-train")
        if ref is None:
            ref = (path, got, digest)
        else:
            if digest != ref[2]:
                raise ExperimentError(f"--merge {path}: its table (digest {digest}) is not {ref[0]}'s (digest {ref[2]})")
            if got["baselines"] != ref[1]["baselines"] or got["baseline_summary"] != ref[1]["baseline_summary"]:
                raise ExperimentError(f"--merge {path}: its baselines differ from {ref[0]}'s (another "
                                      "--baseline-episodes, --random-n or --seed?)")
        for row in got["rows"]:
            key = (row["seq"], _mode(row))
            name = f"{row['seq']} {'dynamic' if row['n'] is None else 'N=' + key[1]}"
            if key not in wanted:
                left.append(name)
                continue
            if key in seen:
                raise ExperimentError(f"--merge: the row {name} is in both {seen[key]} and {path}")
            seen[key] = path
            rows.append(row)
        sources.append(dict(file=str(path), command=got["meta"]["command"]))
    return rows, ref[1], sources, left


def learned_row(report: dict, config, run_dir) -> dict:
    """A Table III row (final epoch, mean and sd over seeds) with the evaluation's standard errors: per
    seed, over its noisy episodes, and of the seeds' mean (sqrt of the summed squares / seeds)."""
    row = final_row(report, config, run_dir)
    seeds = report["final_epoch"]["seeds"]
    for key in ("accuracy", "avg_glances"):
        ses = [s.get(f"{key}_se") for s in seeds]
        if all(v is not None for v in ses):
            row["per_seed"][f"{key}_se"] = ses
            row[f"{key}_se"] = math.sqrt(sum(v * v for v in ses)) / len(ses)
    row["eval_episodes_per_object"] = config.train.final_eval_episodes if config.env.noisy else 1
    row["table_digest"] = report.get("table", {}).get("digest")   # None: a run from before 2026-12-21
    return row


def baseline_rows(summary: dict, b: float, n_max: int) -> list[dict]:
    """The baselines as rows of the same table: random fixed N (its reward at b: the N penalties
    included), then the oracle."""
    penalty = 2.0 * b / n_max
    rows = [dict(name=f"random glances, N = {n}", n=int(n), accuracy=r["accuracy"], accuracy_se=r["se"],
                 avg_glances=float(n), avg_reward=2.0 * r["accuracy"] - 1.0 - penalty * int(n),
                 avg_reward_se=2.0 * r["se"])
            for n, r in summary["random_fixed_n"].items()]
    o = summary["oracle"]
    rows.append(dict(name="Bayes-greedy oracle", n=None, accuracy=o["accuracy"], accuracy_se=o["accuracy_se"],
                     avg_glances=o["glances"], avg_glances_se=o["glances_se"], avg_reward=o.get("reward"),
                     avg_reward_se=o.get("reward_se")))
    return rows


def best_fixed(rows: list[dict]) -> dict:
    """Per model, the fixed-N learned row with the highest mean reward at b (its N penalties included)."""
    best = {}
    for r in rows:
        if r["mode"] == "fixed" and (r["seq"] not in best or r["avg_reward"]["mean"] > best[r["seq"]]["avg_reward"]["mean"]):
            best[r["seq"]] = r
    return {seq: dict(n=r["n"], accuracy=r["accuracy"], avg_reward=r["avg_reward"]) for seq, r in best.items()}


def _se(x, digits: int = 3, unit: str = ""):
    return "" if x is None else f" (± {x:.{digits}f}{unit})"


def _pct(x):
    return None if x is None else 100.0 * x


def markdown(rows: list[dict], baselines: list[dict], summary: dict, meta: dict) -> str:
    b = meta["budget"]
    noise = summary["noise"]
    shift_note = (f"; the env's random shift is modelled ({summary['oracle']['hypotheses']} (object, shift) "
                  "hypotheses under the env's prior, each baseline episode's shift drawn from it; the oracle "
                  "looks ahead by exact table matching: hapticjax/shift_baselines.py)."
                  if summary.get("random_shift") else " (the env's random shift is not modelled).")
    lines = [
        f"# {b['objects']}: learned policies against the table's baselines",
        "",
        f"Generated by `{meta['command']}` on {describe_machine(meta['machine'])}, {meta['date']}.",
        "",
        f"Budget: {describe_budget(b)}, b = {b['b']}; all seeds of a row vmapped in one run. The table: "
        f"{summary['num_objects']} objects x {summary['num_cells']} cells "
        f"({' x '.join(map(str, summary['grid']))} over {', '.join(summary['param_names'])})"
        + (f", built by {ENGINES[meta['table']['backend']]} (digest {meta['table']['digest']})"
           if meta.get("table") else "") + ".",
        "",
        "Learned: the deterministic policy of the **final** epoch, mean ± sample sd over seeds; the evaluation "
        f"runs {meta['eval_episodes_per_object']} noisy episodes per object (the env's observation noise and "
        "random shift), so each seed's numbers are estimates: (± x) is the standard error of the row's mean "
        "from those episodes. Baselines (`hapticjax baselines`, from the same table): "
        f"{summary['episodes_per_object']} noisy episodes per object, (± x) their standard error; noise model "
        f"std {noise['pressure']:g} per taxel, {noise['position'] * 1000:g} mm per position axis, "
        f"{noise['rotation']:.4g} per quaternion component{shift_note} "
        "Reward: +1 right, -1 wrong, -2b/N_max per glance. \"(stochastic)\": the same final-epoch policy sampling "
        + ("its decisions and glances from its own distribution (training drew the mixture component at a "
           f"temperature falling to {b['mixture_temp_final']}, so not as in training)"
           if b.get("mixture_temp_final", 1) != 1 else "its decisions and glances as in training")
        + ", over as many noisy episodes per object. With the random "
        "shift the object lies elsewhere in every episode, and a deterministic policy's first glance is one "
        "fixed place: the two can differ a lot (docs/ycb.md).",
        "",
        "| policy | N | accuracy | avg N | avg reward |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        n = r["n"] if r["mode"] == "fixed" else "dynamic"
        st = r["stochastic"]
        lines.append(f"| {r['seq']} | {n} "
                     f"| {pm(r['accuracy'], 100, 1, ' %')}{_se(_pct(r.get('accuracy_se')), 1, ' pp')} "
                     f"| {pm(r['avg_glances'])}{_se(r.get('avg_glances_se'))} | {pm(r['avg_reward'], digits=3)} |")
        lines.append(f"| {r['seq']} (stochastic) | {n} "
                     f"| {pm(st['accuracy'], 100, 1, ' %')} | {pm(st['avg_glances'])} | {pm(st['avg_reward'], digits=3)} |")
    for r in baselines:
        reward = "-" if r["avg_reward"] is None else f"{r['avg_reward']:.3f}{_se(r.get('avg_reward_se'))}"
        lines.append(f"| {r['name']} | {r['n'] if r['n'] is not None else 'dynamic'} "
                     f"| {100 * r['accuracy']:.1f} %{_se(_pct(r['accuracy_se']), 1, ' pp')} "
                     f"| {r['avg_glances']:.2f}{_se(r.get('avg_glances_se'))} | {reward} |")
    if meta["best_fixed"]:
        lines += ["", "Best fixed-N learned policy (highest mean reward at b): " + "; ".join(
            f"{seq} N = {v['n']}, {pm(v['accuracy'], 100, 1, ' %')}, reward {pm(v['avg_reward'], digits=3)}"
            for seq, v in meta["best_fixed"].items()) + "."]
    lines += ["", "Per seed (final epoch, deterministic): accuracy / avg N / avg reward", ""]
    for r in rows:
        lines.append(f"- {r['seq']} {r['mode']}{'' if r['n'] is None else ' N=' + str(r['n'])}: {seed_cells(r['per_seed'])}")
        lines.append(f"  - stochastic: {seed_cells(r['per_seed_stochastic'])}")
    dynamic = [r for r in rows if r["mode"] == "dynamic"]
    names = summary["object_names"]
    o = summary["oracle"]
    lines += ["", "Per object: accuracy / glances (dynamic rows: mean over seeds)", "",
              "| " + " | ".join(["object"] + [r["seq"] for r in dynamic] + ["oracle", "random N = 1"]) + " |",
              "|---|" + "---|" * (len(dynamic) + 2)]
    r1 = summary["random_fixed_n"].get("1")
    for k, name in enumerate(names):
        cells = [f"{100 * r['per_object'][name]['accuracy']['mean']:.0f} % / "
                 f"{r['per_object'][name]['glances']['mean']:.2f}" for r in dynamic]
        cells.append(f"{100 * o['per_object_accuracy'][k]:.0f} % / {o['per_object_glances'][k]:.2f}")
        cells.append("-" if r1 is None else f"{100 * r1['per_object'][k]:.0f} %")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if meta.get("merged"):
        lines += ["", "Rows joined by `--merge` from (file: the command that wrote it):", ""]
        lines += [f"- `{m['file']}`: `{m['command']}`" for m in meta["merged"]]
        if meta.get("not_merged"):
            lines += ["", "Not in this table (no row among the merged files): " + ", ".join(meta["not_merged"])]
    lines += runs_section(rows, meta.get("missing"), "Runs (directory: how it was produced):")
    other = [r for r in rows if meta.get("table") and r.get("table_digest") not in (None, meta["table"]["digest"])]
    if other:
        lines += ["", "**Trained on another table** than the one above (the baselines'): "
                  + ", ".join(f"{r['seq']} {'dynamic' if r['n'] is None else 'N = ' + str(r['n'])} (digest {r['table_digest']})" for r in other)
                  + ". Their rows and the baselines are not from the same table."]
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    configs = [budget_config(args, seq=seq, fixed_n=0 if mode == "dynamic" else int(mode), b=args.b,
                             checkpoint_every=args.checkpoint_every)
               for seq in args.seq for mode in args.modes]   # bad options fail here, before anything is written
    budget = dict(budget_meta(args, configs[0]), b=args.b)
    if args.merge:   # no object set, no table: every file checked before anything is written
        wanted = {(seq, m) for seq in args.seq for m in args.modes}
        rows, first, sources, left = merged(args.merge, budget, wanted)
        if left:
            print("left out (not in --seq x --modes): " + ", ".join(left), flush=True)
        results = writable_dir(args.results_dir, "--results-dir")
        meta = dict(provenance(SCRIPT, argv), budget=budget, table=first["meta"]["table"], merged=sources,
                    missing=[])
        have = {(r["seq"], _mode(r)) for r in rows}
        meta["not_merged"] = [f"{seq} {'dynamic' if m == 'dynamic' else 'N=' + m}" for seq in args.seq
                              for m in args.modes if (seq, m) not in have]
        return write_results(results, rows, first["baselines"], first["baseline_summary"], meta,
                             configs[0].train.final_eval_episodes)
    from hapticjax import baselines
    from hapticjax.table import (TableError, backend_of, load_or_build_arrays, table_digest, table_from_arrays,
                                 validate_grid)
    from hapticjax.world.objects import load_object_set

    try:
        objects = load_object_set(args.objects)
        validate_grid(args.grid, objects)
    except (ValueError, TableError) as e:
        raise ExperimentError(f"--objects {args.objects} --grid {args.grid}: {e}") from None
    out_dir = writable_dir(args.out_dir, "--out-dir")
    results = writable_dir(args.results_dir, "--results-dir")
    meta = dict(provenance(SCRIPT, argv), budget=budget)

    t0 = time.perf_counter()
    arrays, path, _ = load_or_build_arrays(objects, args.grid, progress=not args.quiet)
    table = table_from_arrays(arrays, objects, args.grid)
    meta["table"] = dict(file=path.name, backend=backend_of(path),
                         digest=table_digest(arrays["pressure"], arrays["pose"]))
    meta["table_s"] = round(time.perf_counter() - t0, 1)
    t_base = time.perf_counter()
    summary = baselines.baselines_summary(table, ns=args.random_n, n_max=args.n_max, b=args.b,
                                          episodes=args.baseline_episodes, seed=args.seed,
                                          shift=configs[0].env.random_shift)
    meta["baselines_s"] = round(time.perf_counter() - t_base, 1)
    base = baseline_rows(summary, args.b, args.n_max)
    o = summary["oracle"]
    print(f"baselines: oracle {100 * o['accuracy']:.1f} % with {o['glances']:.2f} glances; random N = "
          + ", ".join(f"{n}: {100 * r['accuracy']:.1f} %" for n, r in summary["random_fixed_n"].items())
          + f" ({meta['baselines_s']:.0f} s)", flush=True)

    rows, missing = [], []
    for config in configs:
        run_dir = run_dir_of(out_dir, config)
        t_run = time.perf_counter()
        got = train_or_collect(config, run_dir, no_train=args.no_train, missing=missing, table=table,
                               script=SCRIPT, argv=argv, progress=not args.quiet)
        if got is None:
            continue
        report, status = got
        row = learned_row(report, config, run_dir)
        rows.append(row)
        print(row_line(row, status, time.perf_counter() - t_run), flush=True)
    meta["wall_s"] = round(time.perf_counter() - t0, 1)
    meta["missing"] = missing
    return write_results(results, rows, base, summary, meta, configs[0].train.final_eval_episodes)


def write_results(results: Path, rows: list[dict], base: list[dict], summary: dict, meta: dict,
                  eval_episodes: int) -> int:
    """ycb.json and ycb.md of `rows` (sorted by N, then model) with the baselines."""
    rows = sorted(rows, key=lambda r: (r["n"] if r["n"] is not None else math.inf, SEQS.index(r["seq"])))
    meta["best_fixed"] = best_fixed(rows)
    meta["eval_episodes_per_object"] = rows[0]["eval_episodes_per_object"] if rows else eval_episodes
    write_json(results / "ycb.json", dict(meta=meta, rows=rows, baselines=base, baseline_summary=summary))
    (results / "ycb.md").write_text(markdown(rows, base, summary, meta))
    wall = f" ({meta['wall_s']:.0f} s)" if "wall_s" in meta else ""
    print(f"wrote {results / 'ycb.md'} and {results / 'ycb.json'}{wall}")
    return 0


if __name__ == "__main__":
    use_all_cpu_cores()
    sys.exit(run_main(SCRIPT, main, None))
