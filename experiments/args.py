"""The experiment scripts' command-line arguments: a parser whose errors are one line, the argument
types (checked before anything is written), the training budget options every training script takes,
and the Config and the record of the budget they make.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from experiments.script import ExperimentError
from hapticjax.cli import GLANCE_EXPLORATION_OPTIONS, add_glance_exploration_args

RESULTS_DIR = Path("experiments/results")


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, as `hapticjax` does
        raise ExperimentError(message)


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


def add_budget_args(p: argparse.ArgumentParser, *, objects: str = "composite", seeds: int = 5,
                    grid: int = 61) -> None:
    """The options every training experiment takes (defaults: the paper's budget)."""
    p.add_argument("--objects", default=objects, help=f"object set (default {objects})")
    p.add_argument("--grid", type=grid_value, default=grid,
                   help=f"glance-table grid (default {grid}{', the paper' + chr(39) + 's' if grid == 61 else ''}; "
                        "GX,GY,GPHI for a mesh set)")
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


# Learner options budget_meta records that a result written before them lacks, with the value such a
# result was made with (what the option's default does: off); a merge fills them in before comparing.
BUDGET_KEYS_ADDED = {"sigma_final": 0.0, "mixture_temp_final": 1.0}


def budget_meta(args, config) -> dict:
    """The budget a result was made with, as its JSON records it (report.describe_budget words it)."""
    return dict(objects=args.objects, grid=args.grid, epochs=args.epochs, episodes=args.episodes,
                batch_size=config.train.batch_size, pretrain_sequences=args.pretrain_sequences,
                pretrain_max_len=config.pretrain.max_len, seeds=args.seeds, seed=args.seed, n_max=args.n_max,
                eval_episodes=config.train.eval_episodes, final_eval_episodes=config.train.final_eval_episodes,
                sigma_min=config.model.sigma_min, glance_entropy_coef=config.train.glance_entropy_coef,
                state_sigma=config.model.state_sigma, glance_entropy_cap=config.train.glance_entropy_cap,
                glance_grid=config.model.glance_grid, glance_barrier_coef=config.train.glance_barrier_coef,
                b_start=config.train.b_start, b_ramp=config.train.b_ramp, reg_b_ref=config.train.reg_b_ref,
                reg_final=config.train.reg_final, sigma_final=config.train.sigma_final,
                mixture_temp_final=config.train.mixture_temp_final, adv_norm=config.train.adv_norm,
                entropy_coef=config.train.entropy_coef, barrier_coef=config.train.barrier_coef,
                min_glances=config.env.min_glances, rollout=config.train.rollout, preset=args.preset or "default")
