"""The experiments' run directories (`<out-dir>/<seq>-<mode>`, each a `hapticjax.run` run): train one
unless it is complete, resume it when interrupted, refuse one of other options, record each training's
provenance beside it, and read back its config and metrics.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Sequence

from experiments.provenance import provenance
from experiments.script import ExperimentError

PROVENANCE = "provenance.json"   # run_dir/provenance.json: every invocation that trained the run
PRETRAIN_CACHE = ".pretrained"   # <out-dir>/.pretrained: pre-trained parameters shared by the runs in it


def mode_name(config) -> str:
    """A run's mode as its directory names it: 'dynamic', or 'n<N>' for a fixed number of glances."""
    fixed = config.env.fixed_n
    return f"n{fixed}" if fixed else "dynamic"


def run_dir_of(out_dir: str | Path, config) -> Path:
    """`<out-dir>/<seq>-<mode>`: the run directory of `config` (table3.py, ham.py, figures.py's input)."""
    return Path(out_dir) / f"{config.model.seq}-{mode_name(config)}"


def config_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    """'key: A there, B asked' for every (nested, dotted) key in which two config dicts differ."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {va!r} there, {vb!r} asked")
    return out


def completed_report(run_dir: Path) -> dict | None:
    """eval.json of a finished run, or None while the run is unfinished."""
    path = Path(run_dir) / "eval.json"
    if not path.exists():
        return None
    report = json.loads(path.read_text())
    if "seeds" not in report.get("final_epoch", {}):
        raise ExperimentError(f"{path} has no per-seed final-epoch results (written by an older hapticjax); "
                              f"delete {run_dir} to rerun it")
    return report


def complete_run(config, run_dir: str | Path) -> dict | None:
    """eval.json of a finished run of exactly `config` in `run_dir`, None if there is none (yet); a run
    of other options there is an ExperimentError, as in train_run."""
    from hapticjax.config import Config, ConfigError, changed_default_hint

    cfg_path = Path(run_dir) / "config.json"
    if not cfg_path.exists():
        return None
    try:
        old = Config.load(cfg_path)
    except ConfigError as e:
        raise ExperimentError(f"{cfg_path}: {e}; delete {run_dir} or choose another --out-dir") from None
    if old != config:
        a, b = old.to_dict(), config.to_dict()
        raise ExperimentError(f"{run_dir} holds a run with other options ({'; '.join(config_diff(a, b))}); "
                              f"delete it or choose another --out-dir" + changed_default_hint(a, b))
    return completed_report(Path(run_dir))


def train_run(config, run_dir: str | Path, *, table, script: str, argv: Sequence[str], progress: bool = True,
              on_epoch: Callable[[dict], None] | None = None) -> tuple[dict, str]:
    """Train `config` into `run_dir` unless it is already complete; resume an interrupted run.
    Returns (eval.json content, status) with status "skipped", "resumed" or "trained". A directory
    holding a run with other options is an ExperimentError (delete it or choose another directory).
    Each invocation that trains appends its command, machine, date and wall time to provenance.json.
    Runs under one parent directory share pre-trainings (`<parent>/.pretrained`, run_training's
    `pretrain_cache`): Table III's modes of one model pre-train once, to the same parameters."""
    from hapticjax.run import run_training

    run_dir = Path(run_dir)
    resume = (run_dir / "config.json").exists()
    report = complete_run(config, run_dir)
    if report is not None:
        return report, "skipped"
    entry = provenance(script, argv)   # the date is the start of this training
    t0 = time.perf_counter()
    report = run_training(config, run_dir, resume=resume, progress=progress, table=table, on_epoch=on_epoch,
                          pretrain_cache=run_dir.parent / PRETRAIN_CACHE)
    entry.update(wall_s=round(time.perf_counter() - t0, 1), status="resumed" if resume else "trained")
    path = run_dir / PROVENANCE
    history = json.loads(path.read_text()) if path.exists() else []
    path.write_text(json.dumps(history + [entry], indent=2) + "\n")
    return report, entry["status"]


def train_or_collect(config, run_dir: str | Path, *, no_train: bool, missing: list, table, script: str,
                     argv: Sequence[str], progress: bool = True,
                     on_epoch: Callable[[dict], None] | None = None) -> tuple[dict, str] | None:
    """train_run's (report, status); with `no_train` the complete run's report without training
    (status "skipped"), or None for a run that is not complete (its directory appended to `missing`
    and said on stdout): the scripts' --no-train."""
    if not no_train:
        return train_run(config, run_dir, table=table, script=script, argv=argv, progress=progress,
                         on_epoch=on_epoch)
    report = complete_run(config, run_dir)
    if report is None:
        missing.append(str(run_dir))
        print(f"{config.model.seq:<12} {mode_name(config):<8} not run ({run_dir} is not complete)", flush=True)
        return None
    return report, "skipped"


def run_provenance(run_dir: str | Path) -> list[dict]:
    path = Path(run_dir) / PROVENANCE
    return json.loads(path.read_text()) if path.exists() else []


def read_metrics(run_dir: str | Path) -> list[dict]:
    path = Path(run_dir) / "metrics.jsonl"
    if not path.exists():
        raise ExperimentError(f"{run_dir}: no metrics.jsonl")
    return [json.loads(l) for l in path.read_text().splitlines() if l.strip()]


def load_config(run_dir: str | Path):
    from hapticjax.config import Config, ConfigError
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise ExperimentError(f"{run_dir}: no config.json (not a run directory)")
    try:
        return Config.load(path)
    except ConfigError as e:
        raise ExperimentError(f"{path}: {e}") from None
