"""Baselines computed from a glance table, for object sets with no analytic optimum (issue 14 item 5).

A mesh set has no feature tuples, so `optimal.py`'s DP does not apply; these two baselines read only the
table and give the references a learned policy is judged against:

- **random fixed N**: N glance cells drawn uniformly (with replacement) per episode, then the Bayes
  posterior over objects given the N observations, guessed by its argmax. That is the best any
  classifier can do with those glances, so it bounds what a learned classifier does with random glances.
- **Bayes-greedy oracle**: knows the table; before each glance it picks the cell that most reduces the
  expected posterior entropy over objects, observes, updates the posterior, and stops once the
  posterior's maximum reaches `threshold` (or at N_max, or when no cell can still tell the candidates
  apart). It is greedy, so it is a reference to approach, not an optimum: on the composite set it takes
  at least E[N_opt] = 33/13 glances.

The noise model (`NoiseModel`): an observation is the table entry of the true object at the glanced cell,
pressure image and final pad pose, plus independent Gaussian noise of a stated std per taxel, per position
axis and per quaternion component. Both baselines draw their observations from it and classify with its
exact posterior (uniform prior), so the accuracies are Monte Carlo estimates reported with their standard
error (stratified: the same number of episodes per object, so only the spread within an object counts;
a policy that is deterministic per object has standard error 0). The oracle's look-ahead predicts the
next observation as one of the K noise-free table images (weighted by the posterior); as sigma -> 0 this is exact table matching. Exact ties in the posterior (two
objects with identical entries at every glanced cell) are broken uniformly at random, never towards the
lower index. The env's random cell shift (`EnvConfig.random_shift`, on for mesh sets) is modelled by
shift_baselines.py (`baselines_summary(shift=True)`); its `pose_noise` and `object_offset` are not.

Cells are handled over the flattened cell axis, so a table of any number of glance parameters works
(x, y today; x, y, phi for mesh sets). numpy and scipy only: the oracle's loop prunes objects whose
posterior fell below `PRUNE` of the maximum, which keeps each step at C x k x k for the k live candidates.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.special import logsumexp

from hapticjax import optimal
from hapticjax.table import GlanceTable

__all__ = ["NoiseModel", "TableModel", "table_model", "random_fixed_n", "oracle", "baselines_summary",
           "format_baselines"]

PRUNE = 1e-10        # the oracle ignores candidates below this fraction of the posterior's maximum
TIE = 1e-3           # log-posterior gap (nats) below which two objects tie for the guess
MIN_GAIN = 1e-9      # expected entropy reduction (nats) below which no glance is worth taking


@dataclasses.dataclass(frozen=True)
class NoiseModel:
    """Std of the Gaussian observation noise. The env's pressure is noise-free, so `pressure` (per taxel,
    pressure in [0, 1]) is a modelling choice: 0.05 is the per-taxel tolerance the physics checks allow
    between MJX and C MuJoCo (tests/test_ycb_sets.py); real tables' images differ by far more where they
    differ at all (the grid-7 composite table: squared distances 0 or >= 1.9). `position` (m, per axis) is
    the authors' 2 mm pose noise, `rotation` (per quaternion component) their 1.5 deg as sin(1.5 deg / 2)."""

    pressure: float = 0.05
    position: float = 0.002
    rotation: float = math.sin(math.radians(1.5) / 2)

    def __post_init__(self):
        for name in ("pressure", "position", "rotation"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"noise {name}: the std must be a finite number > 0, got {v!r}")


@dataclasses.dataclass(frozen=True)
class TableModel:
    """The table in the noise model's whitened units, cell-major."""

    features: np.ndarray     # [C, K, F] float32: pressure / sigma_p, position / sigma_x, quaternion / sigma_q
    log_lik: np.ndarray      # [C, K, K] float32: -|f_i - f_j|^2 / 2, log-likelihood of object j if i's
                             # noise-free image is seen (0 on the diagonal)
    grid_shape: tuple        # cells per glance parameter (C = prod)
    lo: np.ndarray           # [d] physical value of index 0 per parameter
    hi: np.ndarray           # [d] physical value of the last index (a periodic axis: lo + period)
    param_names: tuple
    object_names: tuple
    periodic: tuple = ()     # per parameter: whether its axis wraps (GlanceTable.periodic)

    @property
    def num_cells(self) -> int:
        return self.features.shape[0]

    @property
    def num_objects(self) -> int:
        return self.features.shape[1]

    def cell_params(self, cell: int) -> dict:
        """{parameter name: physical value} at the centre of a flattened cell."""
        idx = np.unravel_index(int(cell), self.grid_shape)
        out = {}
        for d, (i, g) in enumerate(zip(idx, self.grid_shape)):
            name = self.param_names[d] if d < len(self.param_names) else f"p{d}"
            steps = g if self.periodic and self.periodic[d] else g - 1
            out[name] = float(self.lo[d] + (self.hi[d] - self.lo[d]) * (i / steps if steps > 0 else 0.0))
        return out


def cell_positions(grid_shape: tuple, lo, hi, param_names: tuple) -> np.ndarray:
    """[*grid_shape, 3] the physical (x, y, 0) of each cell's centre (0 on an axis the grid lacks)."""
    out = np.zeros(tuple(grid_shape) + (3,), np.float64)
    for d, name in enumerate(param_names[:len(grid_shape)]):
        if name in ("x", "y"):
            g = grid_shape[d]
            axis = lo[d] + (hi[d] - lo[d]) * np.arange(g) / max(g - 1, 1)
            shape = [1] * len(grid_shape)
            shape[d] = g
            out[..., ("x", "y").index(name)] = axis.reshape(shape)
    return out


def table_model(table: GlanceTable, noise: NoiseModel = NoiseModel()) -> TableModel:
    """Whiten the table's observations and precompute the pairwise log-likelihoods per cell. The pad's
    x and y are taken relative to the glanced cell's centre: within one cell every object shares that
    centre, so no distance changes, and a shifted object's observation (shift_baselines.py) is then
    the table entry it reads, unchanged."""
    pressure = np.asarray(table.pressure, np.float32)
    pose = np.asarray(table.pose, np.float32)
    k = pressure.shape[0]
    grid_shape = tuple(int(g) for g in pressure.shape[1:-2])
    if pose.shape[:-1] != pressure.shape[:-2] or pose.shape[-1] != 7:
        raise ValueError(f"pose {pose.shape} does not match pressure {pressure.shape}")
    c = int(np.prod(grid_shape))
    lo, hi = np.asarray(table.lo, np.float64), np.asarray(table.hi, np.float64)
    centre = cell_positions(grid_shape, lo, hi, tuple(table.param_names)).reshape(1, c, 3)
    feats = np.concatenate([pressure.reshape(k, c, -1) / noise.pressure,
                            (pose.reshape(k, c, 7)[..., :3] - centre) / noise.position,
                            pose.reshape(k, c, 7)[..., 3:] / noise.rotation], axis=-1)
    feats = np.ascontiguousarray(feats.transpose(1, 0, 2), np.float32)               # [C, K, F]
    f64 = feats.astype(np.float64)   # float64: float32's cancellation error (~1e-3 nats) broke near-ties
    sq = np.einsum("ckf,ckf->ck", f64, f64)
    gram = f64 @ f64.transpose(0, 2, 1)                                               # [C, K, K]
    dist = np.maximum(sq[:, :, None] + sq[:, None, :] - 2.0 * gram, 0.0)
    dist[:, np.arange(k), np.arange(k)] = 0.0
    return TableModel(features=feats, log_lik=(-0.5 * dist).astype(np.float32), grid_shape=grid_shape,
                      lo=lo, hi=hi, param_names=tuple(table.param_names), object_names=tuple(table.object_names),
                      periodic=tuple(bool(table.is_periodic(i)) for i in range(len(grid_shape))))


# ----------------------------------------------------------------------------------- shared pieces

def _observation_log_lik(model: TableModel, rng: np.random.Generator, obj: int, cells: np.ndarray) -> np.ndarray:
    """log p(o | j) (up to a constant) for noisy observations o of object `obj` at `cells` [...]: [..., K]."""
    f = model.features[cells]                                                         # [..., K, F]
    obs = f[..., obj, :] + rng.standard_normal(f.shape[:-2] + f.shape[-1:], dtype=np.float32)
    return -0.5 * np.sum(np.square(obs[..., None, :] - f), axis=-1)


def _guess(rng: np.random.Generator, log_post: np.ndarray) -> np.ndarray:
    """argmax over the last axis, exact ties (within TIE nats) broken uniformly at random."""
    ties = log_post >= log_post.max(axis=-1, keepdims=True) - TIE
    return np.argmax(np.where(ties, rng.random(log_post.shape), -1.0), axis=-1)


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    """Mean and standard error of [K, E] per-episode values, E episodes of each object (stratified: the
    objects are fixed and equally weighted, so only the spread within an object is noise)."""
    k, e = x.shape
    x = x.astype(np.float64)
    var = x.var(axis=1, ddof=1) if e > 1 else np.full(k, np.nan)
    return float(x.mean()), float(math.sqrt(var.sum() / e) / k)


def _check_int(name: str, v, lo: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


# ------------------------------------------------------------------------------------ random fixed N

def random_fixed_n(model: TableModel, ns=(1, 2, 3, 4, 5, 6), episodes: int = 200, seed: int = 0) -> dict:
    """{str(N): {accuracy, se, per_object}} for N uniformly random cells and the Bayes posterior's guess.

    `episodes` per object; the N-glance episodes are the first N glances of one max(ns)-glance draw, so
    the accuracies of different N are paired (their differences have less noise than their values)."""
    ns, episodes = check_fixed_n_args(ns, episodes)
    rng = np.random.default_rng(seed)
    k, top = model.num_objects, ns[-1]
    correct = np.zeros((len(ns), k, episodes), bool)
    for obj in range(k):
        cells = rng.integers(0, model.num_cells, size=(episodes, top))
        log_post = np.cumsum(_observation_log_lik(model, rng, obj, cells), axis=1)   # [E, top, K]
        for a, n in enumerate(ns):
            correct[a, obj] = _guess(rng, log_post[:, n - 1]) == obj
    return fixed_n_report(ns, correct)


def check_fixed_n_args(ns, episodes) -> tuple[list[int], int]:
    """(the glance counts sorted and unique, episodes) as ints, or ValueError naming the bad one."""
    ns = sorted({_check_int("N", n, 1) for n in ns})
    if not ns:
        raise ValueError("random fixed N: give at least one N")
    return ns, _check_int("episodes", episodes, 1)


def fixed_n_report(ns: list[int], correct: np.ndarray) -> dict:
    """{str(N): {accuracy, se, per_object}} from the [len(ns), K, E] outcomes."""
    out = {}
    for a, n in enumerate(ns):
        acc, se = _mean_se(correct[a])
        out[str(n)] = {"accuracy": acc, "se": se,
                       "per_object": [float(x) for x in correct[a].mean(axis=1)]}
    return out


# ---------------------------------------------------------------------------------------- the oracle

def expected_entropy(log_lik: np.ndarray, log_post: np.ndarray) -> np.ndarray:
    """[C] expected posterior entropy after one glance per cell, predicting the observation as one of
    the candidates' noise-free images: sum_i p_i H(p'_i), p'_i(j) proportional to p_j exp(L[c, i, j])."""
    lp = log_post - logsumexp(log_post)
    upd = lp[None, None, :] + log_lik                                                 # [C, i, j]
    upd = upd - logsumexp(upd, axis=-1, keepdims=True)
    h = -np.sum(np.exp(upd) * upd, axis=-1)                                           # [C, i]
    return h @ np.exp(lp)


def _oracle_episode(model: TableModel, rng: np.random.Generator, obj: int, n_max: int, threshold: float,
                    min_glances: int, first: int | None) -> tuple[int, list[int]]:
    k = model.num_objects
    log_post = np.zeros(k, np.float64)
    cells: list[int] = []
    while len(cells) < n_max:
        post = np.exp(log_post - logsumexp(log_post))
        if len(cells) >= min_glances and post.max() >= threshold:
            break
        if not cells and first is not None:
            cell = first                         # the uniform prior's choice, the same every episode
        else:
            live = np.flatnonzero(post >= PRUNE * post.max())
            if len(live) == 1 and len(cells) >= min_glances:
                break
            h = expected_entropy(model.log_lik[:, live][:, :, live], log_post[live])
            cell = int(np.argmin(h))             # ties: the lowest flattened cell
            gain = -np.sum(post[live] / post[live].sum() * np.log(post[live] / post[live].sum())) - h[cell]
            if gain < MIN_GAIN and len(cells) >= min_glances:
                break                            # no cell tells the live candidates apart any more
        cells.append(cell)
        log_post = log_post + _observation_log_lik(model, rng, obj, np.asarray(cell))
    return int(_guess(rng, log_post)), cells


def check_oracle_args(n_max, episodes, threshold, min_glances, b) -> tuple[int, int, int]:
    """(n_max, episodes, min_glances) as ints, or ValueError naming the bad argument."""
    n_max = _check_int("n_max", n_max, 1)
    episodes = _check_int("episodes", episodes, 1)
    min_glances = _check_int("min_glances", min_glances, 0)
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not 0 < threshold <= 1:
        raise ValueError(f"threshold must lie in (0, 1], got {threshold!r}")
    if b is not None and not 0 < b < 1:
        raise ValueError(f"b must lie in (0, 1), got {b!r}")
    return n_max, episodes, min_glances


def oracle_report(correct: np.ndarray, glances: np.ndarray, model: TableModel, first: int | None, n_max: int,
                  threshold: float, min_glances: int, b: float | None) -> dict:
    """The oracle's numbers from its [K, E] outcomes: accuracy, glances (and reward at `b`) with their
    standard errors, per object, the glance histogram and the first glance."""
    acc, acc_se = _mean_se(correct)
    mean_glances, glances_se = _mean_se(glances)
    out = {"accuracy": acc, "accuracy_se": acc_se, "glances": mean_glances, "glances_se": glances_se,
           "per_object_accuracy": [float(x) for x in correct.mean(axis=1)],
           "per_object_glances": [float(x) for x in glances.mean(axis=1)],
           "glance_histogram": {str(g): int(c) for g, c in zip(*np.unique(glances, return_counts=True))},
           "reached_n_max": float(np.mean(glances == n_max)),
           "first_cell": first, "first_glance": model.cell_params(first) if first is not None else None,
           "n_max": n_max, "threshold": threshold, "min_glances": min_glances}
    if b is not None:
        reward = np.where(correct, 1.0, -1.0) - 2.0 * b / n_max * glances
        mean_reward, reward_se = _mean_se(reward)
        out.update(b=b, reward=mean_reward, reward_se=reward_se)
    return out


def oracle(model: TableModel, n_max: int = 10, episodes: int = 200, threshold: float = 0.99,
           min_glances: int = 1, b: float | None = 0.25, seed: int = 0) -> dict:
    """The Bayes-greedy oracle's accuracy, glances (and reward at `b`: +1 / -1 and -2 b / N_max per
    glance, the paper's Eqs. 1-2) over `episodes` noisy episodes per object."""
    n_max, episodes, min_glances = check_oracle_args(n_max, episodes, threshold, min_glances, b)
    rng = np.random.default_rng(seed)
    k = model.num_objects
    first = int(np.argmin(expected_entropy(model.log_lik, np.zeros(k)))) if min_glances >= 1 else None
    correct = np.zeros((k, episodes), bool)
    glances = np.zeros((k, episodes), np.int64)
    for obj in range(k):
        for e in range(episodes):
            guess, cells = _oracle_episode(model, rng, obj, n_max, threshold, min_glances, first)
            correct[obj, e], glances[obj, e] = guess == obj, len(cells)
    return oracle_report(correct, glances, model, first, n_max, threshold, min_glances, b)


# ------------------------------------------------------------------------------------- summary / report

def analytic_reference(table: GlanceTable, ns, n_max: int, b: float) -> dict | None:
    """optimal.py's numbers where the table's set has feature tuples (composite sets), else None: the
    check that the oracle stays at or above E[N_opt] and random fixed N below the best fixed-N accuracy."""
    if not table.features:
        return None
    try:
        res = optimal.expected_glances(table.features)
        rew = optimal.reward_optimal(table.features, optimal.penalty(b, n_max), n_max)
    except ValueError:
        return None
    return {"expected_glances": res.expected_glances, "expected_glances_exact": str(res.expected_glances_exact),
            "fixed_n_accuracy": {str(n): optimal.fixed_n_accuracy(table.features, n) for n in sorted(set(ns))},
            "expected_reward": rew.expected_reward, "b": b, "n_max": n_max}


def baselines_summary(table: GlanceTable, *, ns=(1, 2, 3, 4, 5, 6), n_max: int = 10, b: float = 0.25,
                      episodes: int = 200, threshold: float = 0.99, noise: NoiseModel = NoiseModel(),
                      seed: int = 0, shift: bool) -> dict:
    """Everything `hapticjax baselines` reports, as one JSON-serialisable dict. `shift` (no default: the
    table does not say which env it serves): the episodes have the env's random cell shift
    (EnvConfig.random_shift, on by default for mesh sets), and both baselines model it
    (shift_baselines.py)."""
    from hapticjax import shift_baselines

    model = table_model(table, noise)
    if shift:
        sm = shift_baselines.shift_model(model, table)
        random = shift_baselines.random_fixed_n_shifted(sm, ns, episodes, seed)
        best = shift_baselines.oracle_shifted(sm, n_max, episodes, threshold, b=b, seed=seed + 1)
    else:
        random, best = random_fixed_n(model, ns, episodes, seed), oracle(model, n_max, episodes, threshold, b=b,
                                                                        seed=seed + 1)
    return {
        "num_objects": model.num_objects, "object_names": list(model.object_names),
        "grid": list(model.grid_shape), "num_cells": model.num_cells, "param_names": list(model.param_names),
        "episodes_per_object": episodes, "seed": seed, "noise": dataclasses.asdict(noise),
        "random_shift": bool(shift), "random_fixed_n": random, "oracle": best,
        "analytic_optimum": analytic_reference(table, ns, n_max, b) if not shift else None,
    }


def format_baselines(summary: dict) -> str:
    """The small table the CLI prints."""
    n = summary["num_objects"] * summary["episodes_per_object"]
    noise, opt = summary["noise"], summary.get("analytic_optimum")
    lines = [f"{summary['num_objects']} objects, {summary['num_cells']} cells "
             f"({' x '.join(map(str, summary['grid']))} over {', '.join(summary['param_names'])}), "
             f"{summary['episodes_per_object']} episodes per object ({n} in all); noise std: pressure "
             f"{noise['pressure']:g}/taxel, position {noise['position'] * 1000:g} mm, "
             f"quaternion {noise['rotation']:.4g}",
             *([f"random cell shift of the object modelled: {summary['oracle']['hypotheses']} (object, shift) "
                "hypotheses, the env's prior"] if summary.get("random_shift") else []),
             "", "random glances, fixed N (Bayes posterior's guess):",
             f"  {'N':>3}  {'accuracy':>17}" + ("  best fixed-N (optimal.py)" if opt else "")]
    for k, r in summary["random_fixed_n"].items():
        best = f"  {opt['fixed_n_accuracy'][k] * 100:>24.1f}%" if opt else ""
        lines.append(f"  {k:>3}  {r['accuracy'] * 100:>7.1f}% +- {r['se'] * 100:.1f}{best}")
    o = summary["oracle"]
    lines += ["", f"Bayes-greedy oracle (stop at max posterior >= {o['threshold']:g} or N_max = {o['n_max']}):",
              f"  accuracy {o['accuracy'] * 100:.1f}% +- {o['accuracy_se'] * 100:.1f}, "
              f"glances {o['glances']:.3f} +- {o['glances_se']:.3f}"
              + (f", reward at b = {o['b']:g}: {o['reward']:.4f} +- {o['reward_se']:.4f}" if "reward" in o else ""),
              f"  first glance: {', '.join(f'{k} = {v:+.4f}' for k, v in (o['first_glance'] or {}).items())}; "
              f"episodes reaching N_max: {o['reached_n_max'] * 100:.1f}%"]
    if opt:
        lines.append(f"  analytic optimum (optimal.py): E[N_opt] = {opt['expected_glances']:.4f} "
                     f"({opt['expected_glances_exact']}), E[R_opt] at b = {opt['b']:g}: {opt['expected_reward']:.4f}")
    return "\n".join(lines)
