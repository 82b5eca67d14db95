"""What the experiment scripts share: argument parsing with one-line errors (exit status 2), provenance
(command, machine, date), training runs that are skipped when complete and resumed when interrupted,
and reading run directories (eval.json, metrics.jsonl, orbax checkpoints and snapshots).

Only `hapticjax` is imported from here; nothing in `hapticjax` imports `experiments`.
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import platform
import shlex
import shutil
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

from hapticjax.cli import GLANCE_EXPLORATION_OPTIONS, add_glance_exploration_args

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = Path("experiments/results")
EXIT_BAD_INPUT = 2
SNAPSHOTS = "snapshots"     # run_dir/snapshots/<epoch>: copies of the checkpoints Fig. 7 reads
PROVENANCE = "provenance.json"
PRETRAIN_CACHE = ".pretrained"  # <out-dir>/.pretrained: pre-trained parameters shared by the runs in it


class ExperimentError(Exception):
    """Bad input or an unusable directory: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, as `hapticjax` does
        raise ExperimentError(message)


def use_all_cpu_cores() -> None:
    """As the `hapticjax` CLI: one XLA host device per core (the table build shards over them). Call
    before jax is imported; it never overrides a user's XLA_FLAGS."""
    from hapticjax.cli import use_all_cpu_cores as use  # noqa: PLC0415 - imports no jax
    use()


def run_main(name: str, fn: Callable[[list[str]], int], argv: Sequence[str] | None) -> int:
    """Call `fn(argv)`, turning bad input into one line on stderr and exit status 2."""
    from hapticjax.config import ConfigError
    from hapticjax.run import NonFiniteLossError, RunDirError
    from hapticjax.table import TableError
    from hapticjax.world.objects import ObjectSetError

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return fn(argv)
    except (ExperimentError, ConfigError, RunDirError, TableError, ObjectSetError) as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except NonFiniteLossError as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130


# ------------------------------------------------------------------------------------ argument types


def _int_at_least(value: str, least: int) -> int:
    try:
        v = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {value!r}") from None
    if v < least:
        raise argparse.ArgumentTypeError(f"must be >= {least}, got {v}")
    return v


def positive_int(value: str) -> int:
    return _int_at_least(value, 1)


def nonnegative_int(value: str) -> int:
    return _int_at_least(value, 0)


def grid_value(value: str) -> int:
    """The `hapticjax` CLI's --grid type (an integer >= 2), so both say the same."""
    from hapticjax.cli import _grid  # noqa: PLC0415 - imports no jax
    return _grid(value)


def balancing_factor(value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from None
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"b must lie in the open interval (0, 1), got {v}")
    return v


def writable_dir(path: str | Path, what: str) -> Path:
    """Create `path` (and parents) or fail with one line."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ExperimentError(f"{what} {p} exists and is not a directory")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ExperimentError(f"{what} {p}: cannot create it ({e.strerror})") from None
    if not os.access(p, os.W_OK):
        raise ExperimentError(f"{what} {p} is not writable")
    return p


def select_platform(name: str) -> None:
    """'cpu' pins jax to the CPU; 'default' leaves jax's choice (a GPU where there is one). Must run
    before jax touches a device."""
    import jax
    if name == "cpu":
        jax.config.update("jax_platforms", "cpu")


# --------------------------------------------------------------------------------------- provenance


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict:
    """The machine the numbers come from: jax's platform and devices, the CPU, core count, versions."""
    import jax
    devices = jax.devices()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return dict(platform=jax.default_backend(), device_kind=devices[0].device_kind, device_count=len(devices),
                cpu=_cpu_model(), cpu_cores=cores, arch=platform.machine(), jax=jax.__version__,
                python=platform.python_version())


def describe_machine(m: dict) -> str:
    if m["platform"] == "cpu":
        return (f"CPU ({m['cpu']}, {m['cpu_cores']} cores, {m['device_count']} XLA host device"
                f"{'s' if m['device_count'] > 1 else ''}), jax {m['jax']}")
    return (f"{m['device_count']} x {m['device_kind']} ({m['platform']}), host CPU {m['cpu']} "
            f"({m['cpu_cores']} cores), jax {m['jax']}")


def command_line(script: str, argv: Sequence[str]) -> str:
    return shlex.join(["python", f"experiments/{script}.py", *argv])


def provenance(script: str, argv: Sequence[str]) -> dict:
    return dict(command=command_line(script, argv), machine=machine(),
                date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))


# ------------------------------------------------------------------------------------------- stats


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


# --------------------------------------------------------------------------------------- run dirs


def _config_diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _config_diff(va, vb, f"{prefix}{k}.")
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
    from hapticjax.config import Config, ConfigError

    cfg_path = Path(run_dir) / "config.json"
    if not cfg_path.exists():
        return None
    try:
        old = Config.load(cfg_path)
    except ConfigError as e:
        raise ExperimentError(f"{cfg_path}: {e}; delete {run_dir} or choose another --out-dir") from None
    if old != config:
        diff = "; ".join(_config_diff(old.to_dict(), config.to_dict()))
        raise ExperimentError(f"{run_dir} holds a run with other options ({diff}); "
                              f"delete it or choose another --out-dir")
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
        fixed = config.env.fixed_n
        print(f"{config.model.seq:<12} {mode_name(str(fixed) if fixed else 'dynamic'):<8} not run "
              f"({run_dir} is not complete)", flush=True)
        return None
    return report, "skipped"


def run_provenance(run_dir: str | Path) -> list[dict]:
    path = Path(run_dir) / PROVENANCE
    return json.loads(path.read_text()) if path.exists() else []


def run_lines(rows: Sequence[dict]) -> list[str]:
    """Markdown bullets, one per row's run directory: every invocation that trained it (status, date,
    machine, wall time), so a table assembled from runs made on different machines says which was where."""
    lines = []
    for r in rows:
        how = "; ".join(f"{h['status']} {h['date']} on {describe_machine(h['machine'])} in {h['wall_s']:.0f} s"
                        for h in r["provenance"]) or "no provenance.json"
        lines.append(f"- `{r['run_dir']}`: {how}")
    return lines


def snapshot_epochs(requested: Sequence[int], epochs: int, checkpoint_every: int) -> list[int]:
    """The epochs whose checkpoints are kept for Fig. 7: the requested ones up to `epochs`, and the
    last. Each must be a checkpoint epoch (a multiple of checkpoint_every, or the last)."""
    chosen = sorted({e for e in requested if e <= epochs} | {epochs})
    bad = [e for e in chosen if e % checkpoint_every and e != epochs]
    if bad:
        raise ExperimentError(f"--snapshot-epochs {', '.join(map(str, bad))}: not checkpoint epochs "
                              f"(multiples of --checkpoint-every {checkpoint_every}, or the last epoch)")
    return chosen


def snapshotter(run_dir: str | Path, epochs: Sequence[int]) -> Callable[[dict], None]:
    """An `on_epoch` callback for run_training that copies the checkpoint of each epoch in `epochs` to
    run_dir/snapshots/<epoch> (the run's own manager keeps only its latest two)."""
    from hapticjax.checkpoint import checkpoint_dir

    wanted = set(epochs)
    run_dir = Path(run_dir)

    def on_epoch(line: dict) -> None:
        e = line["epoch"]
        if e in wanted:
            src, dst = checkpoint_dir(run_dir) / str(e), run_dir.absolute() / SNAPSHOTS / str(e)
            if dst.exists():
                shutil.rmtree(dst)
            shutil.copytree(src, dst)
    return on_epoch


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


def seed_keys(config):
    """Per seed (init, train, eval) keys, exactly as run_training derives them."""
    import jax
    import jax.numpy as jnp
    from hapticjax.train import split_run_key
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(config.seeds) + config.seed)
    return jax.vmap(split_run_key)(keys)


def run_state_template(config, trainer, table):
    """A RunState of the run's shapes (zeros; pre-training is traced, not run) to restore into."""
    import jax
    import jax.numpy as jnp
    from hapticjax.run import RunState

    k_init = seed_keys(config)[0]
    shapes, _ = jax.eval_shape(jax.vmap(trainer.init_fn, in_axes=(0, None)), k_init, table)
    state = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    s = config.seeds
    return RunState(train=state, best_params=state.params, best_reward=jnp.zeros((s,), jnp.float32),
                    best_epoch=jnp.zeros((s,), jnp.int32), epoch=jnp.zeros((), jnp.int32))


def available_epochs(run_dir: str | Path) -> list[int]:
    """Epochs with a restorable state: snapshots and the run's own (latest) checkpoints."""
    from hapticjax.checkpoint import checkpoint_dir
    run_dir = Path(run_dir)
    found = set()
    for d in (run_dir / SNAPSHOTS, checkpoint_dir(run_dir)):
        if d.is_dir():
            found |= {int(p.name) for p in d.iterdir() if p.name.isdigit()}
    return sorted(found)


def restore_params(run_dir: str | Path, epoch: int, template):
    """The (seed-batched) training parameters of `epoch`, from a snapshot or the run's checkpoints."""
    import jax
    import numpy as np
    import orbax.checkpoint as ocp
    from hapticjax import checkpoint as ckpt

    run_dir = Path(run_dir)
    for root in (run_dir.absolute() / SNAPSHOTS, ckpt.checkpoint_dir(run_dir)):
        if (root / str(epoch)).is_dir():
            absl = logging.getLogger("absl")
            level = absl.level
            absl.setLevel(logging.ERROR)    # orbax warns that a read-only manager saves nothing
            try:
                mngr = ocp.CheckpointManager(root, options=ocp.CheckpointManagerOptions(
                    read_only=True, create=False, enable_async_checkpointing=False))
            finally:
                absl.setLevel(level)
            try:
                state, _ = ckpt.restore(mngr, template, step=epoch)
            except ValueError as e:       # a tree of another structure: written by another version
                raise ExperimentError(f"{root / str(epoch)}: the checkpoint does not match this hapticjax's "
                                      f"training state ({str(e).splitlines()[0][:120]}); rerun that run") from None
            finally:
                mngr.close()
            # host arrays: uncommitted, so jit may place them as its sharding (e.g. over host devices) wants
            return jax.tree.map(np.asarray, state.train.params)
    raise ExperimentError(f"{run_dir}: no checkpoint of epoch {epoch} (have: "
                          f"{', '.join(map(str, available_epochs(run_dir))) or 'none'})")


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(obj, indent=2) + "\n")



def mode_name(mode: str) -> str:
    return "dynamic" if mode == "dynamic" else f"n{mode}"


def parse_mode(value: str) -> str:
    """'dynamic' or a fixed number of glances N >= 1 (as a string)."""
    if value == "dynamic":
        return value
    try:
        n = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"a mode is 'dynamic' or a number of glances, got {value!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"a fixed number of glances must be >= 1, got {n}")
    return str(n)


def final_row(report: dict, config, run_dir: str | Path) -> dict:
    """The final epoch's deterministic results of one run as a Table III row (mean and sd over seeds)."""
    final = report["final_epoch"]
    seeds = final["seeds"]
    fixed = config.env.fixed_n
    per_seed = {k: [s[k] for s in seeds] for k in ("accuracy", "avg_glances", "avg_reward")}
    names = list(final["per_object"])
    return dict(
        seq=config.model.seq, mode="fixed" if fixed else "dynamic", n=fixed or None, seeds=len(seeds),
        accuracy=mean_sd(per_seed["accuracy"]), avg_glances=mean_sd(per_seed["avg_glances"]),
        avg_reward=mean_sd(per_seed["avg_reward"]),
        per_seed=per_seed,
        stochastic={k: mean_sd([s["stochastic"][k] for s in seeds]) for k in ("accuracy", "avg_glances", "avg_reward")},
        per_object={n: dict(accuracy=mean_sd([s["per_object"][n]["accuracy"] for s in seeds]),
                            glances=mean_sd([s["per_object"][n]["glances"] for s in seeds])) for n in names},
        epoch=config.train.epochs, run_dir=str(run_dir), provenance=run_provenance(run_dir))


def add_budget_args(p: argparse.ArgumentParser, *, objects: str = "composite", seeds: int = 5) -> None:
    """The options every training experiment takes (defaults: the paper's budget)."""
    p.add_argument("--objects", default=objects, help=f"object set (default {objects})")
    p.add_argument("--grid", type=grid_value, default=61, help="glance-table grid (default 61, the paper's)")
    p.add_argument("--epochs", type=positive_int, default=200)
    p.add_argument("--episodes", type=positive_int, default=1000, help="per epoch (default 1000)")
    p.add_argument("--batch-size", type=positive_int, default=None, help="episodes per update (default 25)")
    p.add_argument("--pretrain-sequences", type=positive_int, default=10000, help="per object (default 10000)")
    p.add_argument("--pretrain-max-len", type=positive_int, default=None,
                   help="longest pre-training sequence (default 8, the paper's)")
    p.add_argument("--eval-episodes", type=positive_int, default=None,
                   help="stochastic evaluation episodes per object after each epoch (default 10)")
    p.add_argument("--final-eval-episodes", type=positive_int, default=None,
                   help="the same for the final evaluation (default 100)")
    p.add_argument("--seeds", type=positive_int, default=seeds, help=f"seeds vmapped per run (default {seeds})")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="first seed (default 0)")
    p.add_argument("--n-max", type=positive_int, default=10)
    add_glance_exploration_args(p)


def budget_config(args, *, seq: str, fixed_n: int = 0, b: float = 0.25, checkpoint_every: int | None = None):
    """The Config of one run from the budget options (ConfigError on a bad combination)."""
    import dataclasses
    from hapticjax.config import make_config

    if fixed_n > args.n_max:
        raise ExperimentError(f"a fixed number of glances ({fixed_n}) needs --n-max >= {fixed_n}, got {args.n_max}")
    config = make_config(seq=seq, objects=args.objects, grid=args.grid, b=b, n_max=args.n_max, fixed_n=fixed_n,
                         epochs=args.epochs, episodes=args.episodes, batch_size=args.batch_size,
                         pretrain_sequences=args.pretrain_sequences, seed=args.seed, seeds=args.seeds,
                         checkpoint_every=checkpoint_every,
                         **{name: getattr(args, name) for name in GLANCE_EXPLORATION_OPTIONS})
    pre = {} if args.pretrain_max_len is None else dict(max_len=args.pretrain_max_len)
    train = {k: v for k, v in (("eval_episodes", args.eval_episodes),
                               ("final_eval_episodes", args.final_eval_episodes)) if v is not None}
    return dataclasses.replace(config, pretrain=dataclasses.replace(config.pretrain, **pre),
                               train=dataclasses.replace(config.train, **train))


def budget_meta(args, config) -> dict:
    return dict(objects=args.objects, grid=args.grid, epochs=args.epochs, episodes=args.episodes,
                batch_size=config.train.batch_size, pretrain_sequences=args.pretrain_sequences,
                pretrain_max_len=config.pretrain.max_len, seeds=args.seeds, seed=args.seed, n_max=args.n_max,
                eval_episodes=config.train.eval_episodes, final_eval_episodes=config.train.final_eval_episodes,
                sigma_min=config.model.sigma_min, glance_entropy_coef=config.train.glance_entropy_coef,
                state_sigma=config.model.state_sigma, glance_entropy_cap=config.train.glance_entropy_cap,
                glance_grid=config.model.glance_grid, glance_barrier_coef=config.train.glance_barrier_coef,
                b_start=config.train.b_start, b_ramp=config.train.b_ramp, reg_b_ref=config.train.reg_b_ref,
                reg_final=config.train.reg_final, adv_norm=config.train.adv_norm,
                entropy_coef=config.train.entropy_coef, barrier_coef=config.train.barrier_coef,
                min_glances=config.env.min_glances, rollout=config.train.rollout, preset=args.preset or "default")


def describe_budget(b: dict) -> str:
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
    return "".join(f", {p}" for p in parts)
