"""The table's baselines when the env shifts the object by a random whole number of cells (issue 14).

With `EnvConfig.random_shift` on (the default for mesh sets) an episode is object k at a shift s, drawn
as `env.random_shift` draws it: per x and y axis uniformly over the shifts that keep k's footprint on
the grid, so p(k, s) = 1/K x 1/|S_k|. A glance at cell c reads the table at clip(c - s), and the pad's
observed x, y stay those of c (relative to c's centre the observation is the entry read, unchanged:
`baselines.table_model`). `baselines.py` assumes s = 0: against a shifted env it knows where every
object lies, and its one-glance 100 % is out of any policy's reach. Here both baselines reason over
hypotheses h = (k, s) with that prior and classify by the posterior's object marginal:

- **random fixed N**: as `baselines.random_fixed_n`, each episode's shift drawn from the prior; the
  posterior after the N observations under the noise model's exact Gaussian likelihood.
- **Bayes-greedy oracle**: before each glance, the cell whose observation most reduces the expected
  entropy of the object marginal, predicted by **exact table matching**: hypotheses whose table
  entries at the cell fall in the same bin (every whitened feature rounded to a whole noise std)
  would see the same observation, the others tell apart for certain. Bins are a coarse stand-in for
  "alike under the noise": two nearly equal entries on either side of a bin edge count as different
  (on the grid-9 YCB table 672 pairs of entries in different bins lie within 1 std, d^2 < 1, and the
  widest bin holds entries d^2 = 0.38 apart), so the look-ahead can over-rate a cell; it only picks
  cells, and never a cell already glanced in the episode. The posterior itself is
  updated with the exact Gaussian likelihood; hypotheses below `baselines.PRUNE` of the maximum are
  dropped. It stops as `baselines.oracle` does (max object posterior >= threshold, N_max, one object
  left, or no cell with an expected gain) and does not glance one cell twice in an episode (by exact
  matching a repeat tells nothing; only when every cell is glanced and more glances are forced). The choice depends only on the live hypotheses and their weights,
  so it is memoised on them (weights rounded to `MEMO_NATS`): the first glance is one computation for
  every episode, and so is the glance after a common miss.

Costs: the look-ahead sorts a [cells, live hypotheses] array (in chunks of `CHUNK` elements). On the
2-core CPU the 12-object grid-9 YCB table (235 hypotheses) takes 6 s for both baselines at 200 episodes
per object; a 31 x 31 x 9 stand-in (the grid-9 cells repeated, 1,428 hypotheses) 11 s to set up, 4 s
for the oracle at 20 episodes per object (docs/ycb.md).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy.special import logsumexp

from hapticjax.baselines import (MIN_GAIN, PRUNE, TableModel, _guess, check_fixed_n_args, check_oracle_args,
                                 fixed_n_report, oracle_report)
from hapticjax.table import GlanceTable, footprint_of

__all__ = ["ShiftModel", "shift_model", "random_fixed_n_shifted", "oracle_shifted"]

MEMO_NATS = 0.05     # the oracle's memo rounds each live hypothesis's log-weight to this
CHUNK = 4_000_000    # cells x hypotheses per block of the look-ahead


@dataclasses.dataclass(frozen=True)
class ShiftModel:
    """The hypotheses (object, shift) over a TableModel, hypotheses grouped by object."""

    table: TableModel
    objects: np.ndarray      # [H] int64 object of each hypothesis (non-decreasing)
    shifts: np.ndarray       # [H, d] int64 cell shift (0 on axes that are not x or y)
    log_prior: np.ndarray    # [H] float64: -log K - log |S_k|
    read: np.ndarray         # [C, H] int32 flattened cell read when glancing at cell c
    entry_class: np.ndarray  # [C, K] int32: equal where two table entries match (one-std bins)
    starts: np.ndarray       # [K] first hypothesis of each object

    @property
    def num_hypotheses(self) -> int:
        return self.objects.shape[0]

    def object_log_post(self, log_post: np.ndarray) -> np.ndarray:
        """[..., K] log of the object marginal of a hypothesis log-posterior [..., H] (unnormalised)."""
        m = np.max(log_post, axis=-1, keepdims=True)
        m = np.where(np.isfinite(m), m, 0.0)
        with np.errstate(divide="ignore"):
            return np.log(np.add.reduceat(np.exp(log_post - m), self.starts, axis=-1)) + m

    def predicted(self, cells: np.ndarray, hyps: np.ndarray) -> np.ndarray:
        """[..., F] whitened noise-free observation of hypotheses `hyps` glancing at `cells` (broadcast)."""
        return self.table.features[self.read[cells, hyps], self.objects[hyps]]

    def observe(self, rng: np.random.Generator, cell: int, hyp: int) -> np.ndarray:
        """[F] one noisy observation of hypothesis `hyp` (the episode's truth) at `cell`."""
        f = self.predicted(np.asarray(cell), np.asarray(hyp))
        return f + rng.standard_normal(f.shape, dtype=np.float32)

    def log_lik(self, obs: np.ndarray, cell: int, hyps: np.ndarray) -> np.ndarray:
        """[len(hyps)] Gaussian log-likelihood (up to a constant) of `obs` at `cell` per hypothesis."""
        f = self.predicted(np.full(hyps.shape, cell), hyps)
        return -0.5 * np.sum(np.square(f - obs), axis=-1, dtype=np.float64)


def shift_model(model: TableModel, table: GlanceTable) -> ShiftModel:
    """Every (object, shift) hypothesis the env's random shift can draw on `table`, whose whitened
    entries `model` holds (baselines.table_model of the same table)."""
    grid = model.grid_shape
    d, k, c = len(grid), model.num_objects, model.num_cells
    fp = np.asarray(table.footprint if table.footprint is not None else footprint_of(table.pressure), np.int64)
    positional = [i < len(model.param_names) and model.param_names[i] in ("x", "y") for i in range(d)]
    objects, shifts, log_prior = [], [], []
    for obj in range(k):
        ranges = [np.arange(-fp[obj, i, 0], grid[i] - fp[obj, i, 1]) if positional[i] else np.zeros(1, np.int64)
                  for i in range(d)]
        grid_s = np.stack(np.meshgrid(*ranges, indexing="ij"), -1).reshape(-1, d)
        objects.append(np.full(len(grid_s), obj))
        shifts.append(grid_s)
        log_prior.append(np.full(len(grid_s), -math.log(k) - math.log(len(grid_s))))
    objects, shifts = np.concatenate(objects), np.concatenate(shifts)
    idx = np.stack(np.unravel_index(np.arange(c), grid), -1)                          # [C, d]
    read = np.zeros((c, len(objects)), np.int64)
    stride = 1
    for i in reversed(range(d)):
        read += np.clip(idx[:, None, i] - shifts[None, :, i], 0, grid[i] - 1) * stride
        stride *= grid[i]
    bins = np.rint(model.features.reshape(c * k, -1)).astype(np.int32)               # one-std bins
    _, entry_class = np.unique(bins, axis=0, return_inverse=True)
    return ShiftModel(table=model, objects=objects, shifts=shifts, log_prior=np.concatenate(log_prior),
                      read=read.astype(np.int32), entry_class=entry_class.reshape(c, k).astype(np.int32),
                      starts=np.searchsorted(objects, np.arange(k)))


# ------------------------------------------------------------------------------------ random fixed N

def random_fixed_n_shifted(sm: ShiftModel, ns=(1, 2, 3, 4, 5, 6), episodes: int = 200, seed: int = 0) -> dict:
    """baselines.random_fixed_n against the shifted env: {str(N): {accuracy, se, per_object}}."""
    ns, episodes = check_fixed_n_args(ns, episodes)
    rng = np.random.default_rng(seed)
    k, top, h = sm.table.num_objects, ns[-1], sm.num_hypotheses
    block = max(1, 4 * CHUNK // (h * sm.table.features.shape[-1]))    # [E, H, F] float32 blocks of <= 64 MB
    correct = np.zeros((len(ns), k, episodes), bool)
    hyps = np.arange(h)
    for obj in range(k):
        mine = np.flatnonzero(sm.objects == obj)
        truth = rng.choice(mine, size=episodes)
        cells = rng.integers(0, sm.table.num_cells, size=(episodes, top))
        for e0 in range(0, episodes, block):
            sl = slice(e0, min(e0 + block, episodes))
            log_post = np.broadcast_to(sm.log_prior, (sl.stop - sl.start, h)).copy()
            for t in range(top):
                c = cells[sl, t]
                obs = sm.predicted(c, truth[sl])
                obs = obs + rng.standard_normal(obs.shape, dtype=np.float32)
                f = sm.predicted(c[:, None], hyps[None, :])                               # [E, H, F]
                log_post += -0.5 * np.sum(np.square(f - obs[:, None, :]), axis=-1, dtype=np.float64)
                if t + 1 in ns:
                    correct[ns.index(t + 1), obj, sl] = _guess(rng, sm.object_log_post(log_post)) == obj
    return fixed_n_report(ns, correct)


# ---------------------------------------------------------------------------------------- the oracle

def _sum_xlogx_of_groups(keys: np.ndarray, w: np.ndarray) -> np.ndarray:
    """[M] sum over the distinct values of each row of `keys` [M, L] of W log W, W the summed `w` [M, L]
    of that value (rows sorted by key first)."""
    order = np.argsort(keys, axis=1, kind="stable")
    ks = np.take_along_axis(keys, order, 1)
    cs = np.cumsum(np.take_along_axis(w, order, 1), axis=1)
    end = np.ones(ks.shape, bool)
    end[:, :-1] = ks[:, 1:] != ks[:, :-1]
    ce = np.where(end, cs, 0.0)
    prev = np.zeros_like(cs)
    prev[:, 1:] = np.maximum.accumulate(ce, axis=1)[:, :-1]
    seg = np.where(end, cs - prev, 0.0)
    return np.sum(seg * np.log(np.where(seg > 0, seg, 1.0)), axis=1)


def expected_object_entropy(sm: ShiftModel, live: np.ndarray, log_w: np.ndarray) -> np.ndarray:
    """[C] expected entropy of the object marginal after one glance per cell, by exact table matching,
    for the live hypotheses `live` [L] with log-weights `log_w` [L]:
    sum_g W_g log W_g - sum_{g, k} W_gk log W_gk over the classes g of entries the hypotheses read."""
    w = np.exp(log_w - logsumexp(log_w))
    k = sm.table.num_objects
    obj = sm.objects[live]
    c = sm.table.num_cells
    out = np.empty(c)
    step = max(1, CHUNK // max(len(live), 1))
    for c0 in range(0, c, step):
        cells = np.arange(c0, min(c0 + step, c))
        cls = sm.entry_class[sm.read[cells][:, live], obj[None, :]].astype(np.int64)  # [M, L]
        wb = np.broadcast_to(w, cls.shape)
        out[c0:c0 + len(cells)] = _sum_xlogx_of_groups(cls, wb) - _sum_xlogx_of_groups(cls * k + obj, wb)
    return out


def _live(log_post: np.ndarray) -> np.ndarray:
    """The hypotheses not pruned: within PRUNE of the posterior's maximum."""
    return np.flatnonzero(log_post >= log_post.max() + math.log(PRUNE))


def _choose(sm: ShiftModel, log_post: np.ndarray, live: np.ndarray, glanced: list[int],
            memo: dict) -> tuple[int, float]:
    """(cell, expected gain in nats) of the greedy glance for the hypothesis log-posterior `log_post`
    [H] and its live hypotheses `live` (_live), memoised on them and their rounded log-weights (and the
    cells already glanced)."""
    rel = log_post[live] - log_post[live].max()
    key = (live.tobytes(), np.rint(rel / MEMO_NATS).astype(np.int64).tobytes(), tuple(sorted(glanced)))
    if key not in memo:
        h = expected_object_entropy(sm, live, rel)
        if glanced and len(set(glanced)) < len(h):
            h[np.asarray(glanced)] = np.inf
        cell = int(np.argmin(h))                 # ties: the lowest flattened cell
        p = np.exp(rel - logsumexp(rel))
        p_obj = np.bincount(sm.objects[live], weights=p, minlength=sm.table.num_objects)
        h0 = -float(np.sum(p_obj * np.log(np.where(p_obj > 0, p_obj, 1.0))))
        memo[key] = (cell, h0 - float(h[cell]))
    return memo[key]


def _episode(sm: ShiftModel, rng: np.random.Generator, obj: int, truth: int, n_max: int, threshold: float,
             min_glances: int, memo: dict) -> tuple[int, list[int]]:
    log_post = sm.log_prior.copy()
    cells: list[int] = []
    while len(cells) < n_max:
        lp = sm.object_log_post(log_post)
        if len(cells) >= min_glances and np.exp(lp - logsumexp(lp)).max() >= threshold:
            break
        live = _live(log_post)
        if len(cells) >= min_glances and np.all(sm.objects[live] == sm.objects[live[0]]):
            break                                # one object left (wherever it lies)
        cell, gain = _choose(sm, log_post, live, cells, memo)
        if gain < MIN_GAIN and len(cells) >= min_glances:
            break                                # no cell tells the live objects apart any more
        cells.append(cell)
        updated = np.full_like(log_post, -np.inf)
        updated[live] = log_post[live] + sm.log_lik(sm.observe(rng, cell, truth), cell, live)
        log_post = updated
    return int(_guess(rng, sm.object_log_post(log_post))), cells


def oracle_shifted(sm: ShiftModel, n_max: int = 10, episodes: int = 200, threshold: float = 0.99,
                   min_glances: int = 1, b: float | None = 0.25, seed: int = 0) -> dict:
    """baselines.oracle against the shifted env (module doc): the same keys, plus the number of
    hypotheses and of distinct look-ahead computations. Each episode's shift is drawn from the prior."""
    n_max, episodes, min_glances = check_oracle_args(n_max, episodes, threshold, min_glances, b)
    rng = np.random.default_rng(seed)
    k = sm.table.num_objects
    memo: dict = {}
    first = _choose(sm, sm.log_prior, _live(sm.log_prior), [], memo)[0] if min_glances >= 1 else None
    correct = np.zeros((k, episodes), bool)
    glances = np.zeros((k, episodes), np.int64)
    for obj in range(k):
        truths = rng.choice(np.flatnonzero(sm.objects == obj), size=episodes)
        for e in range(episodes):
            guess, cells = _episode(sm, rng, obj, int(truths[e]), n_max, threshold, min_glances, memo)
            correct[obj, e], glances[obj, e] = guess == obj, len(cells)
    return dict(oracle_report(correct, glances, sm.table, first, n_max, threshold, min_glances, b),
                hypotheses=sm.num_hypotheses, look_aheads=len(memo))
