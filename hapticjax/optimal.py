"""The analytic optimum of the composite-object task (paper Sec. IV-B/IV-C, Tables I-II, Fig. 5).

Every learned policy is judged against these numbers, so they are computed exactly by dynamic programming
over knowledge states rather than taken from the paper. A knowledge state is the set of objects still
consistent with what has been felt plus the mask of sockets already glanced at; a glance at a socket
reveals that socket's feature exactly, and objects have a uniform prior.

Candidate sets are int bitmasks (bit k = object k) so states hash cheaply; the number of reachable
states is at most 2**sockets * objects, so the DPs are instant for any realistic set. The glance-count
DPs use exact fractions, which makes ties (and hence the tie-breaking rule) exact: among equally good
glance locations the lowest socket index is taken, everywhere in this module.

Depends on numpy only; matplotlib is imported inside `plot_n_opt_histogram`.
"""

from __future__ import annotations

import dataclasses
from fractions import Fraction
from functools import lru_cache

import numpy as np

__all__ = [
    "OptimalResult", "RewardOptimum", "expected_glances", "fixed_n_accuracy", "reward_optimal",
    "penalty", "optimal_summary", "format_summary", "plot_n_opt_histogram",
]

_TOL = 1e-12  # float tie tolerance in the reward DP (the glance-count DPs are exact)


# --------------------------------------------------------------------------------------------- input

def _features_and_names(features) -> tuple[np.ndarray, tuple[str, ...]]:
    """Accept an ObjectSet or a sequence of equal-length feature tuples; reject indistinguishable sets,
    because no policy can ever identify one of two identical objects (the glance DP would not end)."""
    names = None
    if hasattr(features, "features") and hasattr(features, "object_names"):
        names = tuple(features.object_names)
        features = features.features
    rows = [tuple(int(f) for f in row) for row in features]
    if not rows:
        raise ValueError("the object set is empty (a HAM set has no feature tuples)")
    width = len(rows[0])
    if width == 0 or any(len(r) != width for r in rows):
        raise ValueError(f"all feature tuples must have the same non-zero length, got {sorted({len(r) for r in rows})}")
    if names is None or len(names) != len(rows):
        names = tuple(f"object{k}" for k in range(len(rows)))
    seen: dict[tuple[int, ...], int] = {}
    for k, r in enumerate(rows):
        if r in seen:
            j = seen[r]
            raise ValueError(
                f"objects {j} ({names[j]}) and {k} ({names[k]}) have identical features {r}: "
                "they can never be told apart")
        seen[r] = k
    return np.asarray(rows, dtype=np.int64), names


def _splitter(feats: np.ndarray):
    """Return split(cands, socket) -> ((feature, sub-bitmask), ...) sorted by feature, memoised."""
    n_obj = feats.shape[0]

    @lru_cache(maxsize=None)
    def split(cands: int, socket: int) -> tuple[tuple[int, int], ...]:
        groups: dict[int, int] = {}
        for k in range(n_obj):
            if cands >> k & 1:
                f = int(feats[k, socket])
                groups[f] = groups.get(f, 0) | (1 << k)
        return tuple(sorted(groups.items()))

    return split


def _count(mask: int) -> int:
    return mask.bit_count()


def _members(mask: int) -> list[int]:
    return [k for k in range(mask.bit_length()) if mask >> k & 1]


# ------------------------------------------------------------------------------- E[N_opt] (Sec. IV-C)

@dataclasses.dataclass(frozen=True)
class OptimalResult:
    """The glance-minimising policy that always ends with a unique candidate.

    `first_location[s]`: expected total glances when the first glance is at socket s (Table II, t = 0).
    `per_object[k]`: N_opt of object k under the policy (ties -> lowest socket, so this is deterministic).
    `table_ii`: the t = 0 row and the t = 1 rows for the best first socket, as dicts (see `_table_rows`).
    `decision_tree`: nested {"socket", "branches": [{"feature", "prob", "child"}]}, leaves {"object"}.
    """

    expected_glances: float
    expected_glances_exact: Fraction
    first_location: list[float]
    best_first_location: int
    per_object: list[int]
    table_ii: list[dict]
    decision_tree: dict
    object_names: tuple[str, ...]


def _glance_dp(feats: np.ndarray):
    """V(cands, observed) = 0 if one candidate, else min over unobserved s of Q(cands, observed, s),
    Q = 1 + sum_f P(f) V(cands_f, observed | s). Glancing at an uninformative unobserved socket is allowed
    (it only marks the socket observed), which is what Table II's 2.00 entries count."""
    split = _splitter(feats)
    n_sock = feats.shape[1]

    @lru_cache(maxsize=None)
    def value(cands: int, observed: int) -> Fraction:
        if _count(cands) <= 1:
            return Fraction(0)
        return min(q(cands, observed, s) for s in range(n_sock) if not observed >> s & 1)

    @lru_cache(maxsize=None)
    def q(cands: int, observed: int, s: int) -> Fraction:
        n = _count(cands)
        total = Fraction(1)
        for _, sub in split(cands, s):
            total += Fraction(_count(sub), n) * value(sub, observed | 1 << s)
        return total

    def best(cands: int, observed: int) -> int | None:
        """Optimal socket, ties broken towards the lowest index; None once identified."""
        if _count(cands) <= 1:
            return None
        v = value(cands, observed)
        return next(s for s in range(n_sock) if not observed >> s & 1 and q(cands, observed, s) == v)

    return value, q, best, split


def _table_rows(feats, value, q, best, split, all_mask: int, s0: int) -> list[dict]:
    """Table II: the t = 0 row, and one t = 1 row per feature seen at the best first socket s0.
    `glance[s]` = expected remaining glances (this one included) if the next glance is at s, None for
    an already observed socket, 0 for every s once the row's candidate set is a single object."""
    n_obj, n_sock = feats.shape
    rows = [{"step": 0, "prob": 1.0, "knowledge": [None] * n_sock, "count": n_obj,
             "glance": [float(q(all_mask, 0, s)) for s in range(n_sock)], "best": s0}]
    obs = 1 << s0
    for f, sub in split(all_mask, s0):
        single = _count(sub) == 1
        knowledge = [None] * n_sock
        knowledge[s0] = f
        rows.append({
            "step": 1, "prob": _count(sub) / n_obj, "knowledge": knowledge, "count": _count(sub),
            "glance": [None if s == s0 else (0.0 if single else float(q(sub, obs, s))) for s in range(n_sock)],
            "best": best(sub, obs),
        })
    return rows


def expected_glances(features) -> OptimalResult:
    """E[N_opt] of the optimal exploration policy and its Table II / Fig. 5 breakdown.

    `features`: an ObjectSet or a sequence of equal-length feature tuples. Raises ValueError for
    identical objects. For Table I: E[N_opt] = 33/13 and first_location = (2.846, 2.923, 3.077, 2.538).
    """
    feats, names = _features_and_names(features)
    n_obj, n_sock = feats.shape
    value, q, best, split = _glance_dp(feats)
    all_mask = (1 << n_obj) - 1
    first = [q(all_mask, 0, s) for s in range(n_sock)] if n_obj > 1 else [Fraction(0)] * n_sock
    s0 = best(all_mask, 0)

    def tree(cands: int, observed: int) -> dict:
        s = best(cands, observed)
        if s is None:
            return {"object": _members(cands)[0]}
        n = _count(cands)
        return {"socket": s, "branches": [
            {"feature": f, "prob": _count(sub) / n, "child": tree(sub, observed | 1 << s)}
            for f, sub in split(cands, s)]}

    dtree = tree(all_mask, 0)
    per_object = [0] * n_obj

    def walk(node: dict, depth: int) -> None:
        if "object" in node:
            per_object[node["object"]] = depth
        else:
            for br in node["branches"]:
                walk(br["child"], depth + 1)

    walk(dtree, 0)
    exact = value(all_mask, 0)
    assert Fraction(sum(per_object), n_obj) == exact  # the tree realises the DP value
    return OptimalResult(
        expected_glances=float(exact), expected_glances_exact=exact,
        first_location=[float(v) for v in first], best_first_location=s0 if s0 is not None else 0,
        per_object=per_object,
        table_ii=_table_rows(feats, value, q, best, split, all_mask, s0) if s0 is not None else [],
        decision_tree=dtree, object_names=names)


# ------------------------------------------------------------------------------ fixed-N accuracy

def fixed_n_accuracy(features, n: int) -> float:
    """Best achievable accuracy with exactly n glances (adaptive sockets, then guess a candidate).

    DP maximising the expected number of identified objects: with no glances left, a candidate set
    yields exactly one correct object under the uniform prior, whichever is guessed. Repeated or extra
    glances are allowed but never help, so n >= sockets gives 1.0. For Table I: 5, 9, 12, 13 / 13.
    """
    feats, _ = _features_and_names(features)
    if isinstance(n, bool) or int(n) != n or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    n_obj, n_sock = feats.shape
    split = _splitter(feats)
    full = (1 << n_sock) - 1

    @lru_cache(maxsize=None)
    def identified(cands: int, observed: int, left: int) -> int:
        if left == 0 or _count(cands) == 1 or observed == full:
            return 1
        return max(sum(identified(sub, observed | 1 << s, left - 1) for _, sub in split(cands, s))
                   for s in range(n_sock) if not observed >> s & 1)

    return identified((1 << n_obj) - 1, 0, int(n)) / n_obj


# ----------------------------------------------------------------------------- reward optimum (Eq. 1-2)

def penalty(b: float, n_max: int, r_correct: float = 1.0) -> float:
    """Glance penalty p = -2 r_c+ b / N_max (Eq. 2): b in (0, 1) keeps a correct answer after N_max
    glances worth more than an instant wrong one (Eq. 1)."""
    if not 0.0 < b < 1.0:
        raise ValueError(f"balancing factor b must lie in (0, 1), got {b}")
    if isinstance(n_max, bool) or int(n_max) != n_max or n_max < 1:
        raise ValueError(f"n_max must be a positive integer, got {n_max!r}")
    return -2.0 * r_correct * b / n_max


@dataclasses.dataclass(frozen=True)
class RewardOptimum:
    """Bellman optimum of the episode reward and the statistics of the policy attaining it."""

    expected_reward: float
    expected_glances: float
    accuracy: float
    stops_at_once: bool


def reward_optimal(features, p: float, n_max: int, r_correct: float = 1.0,
                   r_wrong: float = -1.0) -> RewardOptimum:
    """E[R_opt] for glance penalty p <= 0 and at most n_max glances (paper Eq. 1-2).

    In every state the agent may STOP and classify (reward r_correct * P + r_wrong * (1 - P) with
    P = 1 / #candidates, uniform prior) or GLANCE at an unobserved socket for reward p; after n_max
    glances it must classify. Stopping before the first glance is allowed (a uniform guess over all
    objects), since the paper's decision network also acts on the start token g_0. Re-glancing an
    observed socket costs p and reveals nothing, so it is never taken. Ties prefer STOP, then the
    lowest socket. For Table I with p = -0.05, n_max = 10: 1 - 0.05 * 33/13 = 0.8731.
    """
    feats, _ = _features_and_names(features)
    if p > 0:
        raise ValueError(f"the glance penalty must be <= 0, got {p}")
    if isinstance(n_max, bool) or int(n_max) != n_max or n_max < 0:
        raise ValueError(f"n_max must be a non-negative integer, got {n_max!r}")
    n_obj, n_sock = feats.shape
    split = _splitter(feats)

    @lru_cache(maxsize=None)
    def solve(cands: int, observed: int, left: int) -> tuple[float, float, float]:
        """(value, expected glances, P(correct)) of the optimal policy from this state."""
        acc = 1.0 / _count(cands)
        best = (r_correct * acc + r_wrong * (1.0 - acc), 0.0, acc)
        if left == 0:
            return best
        for s in range(n_sock):
            if observed >> s & 1:
                continue
            n = _count(cands)
            v, g, a = p, 1.0, 0.0
            for _, sub in split(cands, s):
                w = _count(sub) / n
                cv, cg, ca = solve(sub, observed | 1 << s, left - 1)
                v, g, a = v + w * cv, g + w * cg, a + w * ca
            if v > best[0] + _TOL:
                best = (v, g, a)
        return best

    v, g, a = solve((1 << n_obj) - 1, 0, int(n_max))
    return RewardOptimum(expected_reward=v, expected_glances=g, accuracy=a, stops_at_once=g == 0.0)


# ------------------------------------------------------------------------------------- summary / report

def optimal_summary(features, b: float = 0.25, n_max: int = 10) -> dict:
    """Everything the `hapticjax optimal` command reports, as one JSON-serialisable dict."""
    res = expected_glances(features)
    n_sock = len(res.first_location)
    p = penalty(b, n_max)
    rew = reward_optimal(features, p, n_max)
    hist: dict[str, int] = {}
    for v in res.per_object:
        hist[str(v)] = hist.get(str(v), 0) + 1
    return {
        "num_objects": len(res.per_object),
        "num_sockets": n_sock,
        "object_names": list(res.object_names),
        "expected_glances": res.expected_glances,
        "expected_glances_exact": str(res.expected_glances_exact),
        "first_location": res.first_location,
        "best_first_location": res.best_first_location,
        "per_object": res.per_object,
        "n_opt_histogram": dict(sorted(hist.items(), key=lambda kv: int(kv[0]))),
        "table_ii": res.table_ii,
        "fixed_n_accuracy": {str(n): fixed_n_accuracy(features, n) for n in range(1, n_sock + 1)},
        "b": b,
        "n_max": n_max,
        "penalty": p,
        "expected_reward": rew.expected_reward,
        "reward_policy": {"expected_glances": rew.expected_glances, "accuracy": rew.accuracy},
        "decision_tree": res.decision_tree,
    }


def format_summary(summary: dict) -> str:
    """Human-readable report: E[N_opt], a Table II-like layout, per-object N_opt, fixed-N accuracy, E[R]."""
    n_sock = summary["num_sockets"]
    lines = [f"E[N_opt] = {summary['expected_glances']:.4f} ({summary['expected_glances_exact']}) over "
             f"{summary['num_objects']} objects; best first glance location: {summary['best_first_location']}",
             "", "Expected glances per glance location (Table II; * = chosen, '-' = already observed)"]
    head = f"{'step':<5}{'prob':>6}  {'knowledge':<{max(12, 3 * n_sock + 2)}}{'count':>6}  " + \
        "".join(f"{s:>8}" for s in range(n_sock))
    lines.append(head)
    for row in summary["table_ii"]:
        know = "(" + ", ".join("-" if f is None else str(f) for f in row["knowledge"]) + ")"
        cells = "".join(
            f"{'-':>8}" if v is None else f"{(('*' if row['best'] == s else '') + f'{v:.2f}'):>8}"
            for s, v in enumerate(row["glance"]))
        lines.append(f"{'t=' + str(row['step']):<5}{row['prob'] * 100:>5.0f}%  "
                     f"{know:<{max(12, 3 * n_sock + 2)}}{row['count']:>6}  {cells}")
    lines += ["", "N_opt per object:"]
    for name, v in zip(summary["object_names"], summary["per_object"]):
        lines.append(f"  {name:<12} {v}")
    lines.append("N_opt histogram: " + ", ".join(f"{k} glances: {c}" for k, c in summary["n_opt_histogram"].items()))
    lines += ["", "Best accuracy with exactly N glances:"]
    for n, a in summary["fixed_n_accuracy"].items():
        lines.append(f"  N={n}: {a * 100:.1f}%")
    rp = summary["reward_policy"]
    lines += ["", f"Reward optimum (b={summary['b']}, N_max={summary['n_max']}, p={summary['penalty']:.4g}): "
              f"E[R_opt] = {summary['expected_reward']:.4f} with {rp['expected_glances']:.4f} glances "
              f"and {rp['accuracy'] * 100:.1f}% accuracy"]
    return "\n".join(lines)


def plot_n_opt_histogram(summary: dict, path) -> None:
    """Fig. 5: (a) N_opt per object, (b) histogram of N_opt over the set; writes a PNG to `path`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    per = np.asarray(summary["per_object"])
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(10, 3.6))
    ax_a.bar(np.arange(per.size), per, color="tab:blue")
    ax_a.axhline(summary["expected_glances"], color="k", ls="--", lw=1,
                 label=f"E[N_opt] = {summary['expected_glances']:.2f}")
    ax_a.set(xlabel="object index", ylabel="N_opt", title="(a) object-specific N_opt", xticks=np.arange(per.size))
    ax_a.legend(loc="upper left", fontsize=8)
    values = np.arange(0, int(per.max(initial=0)) + 1)
    ax_b.bar(values, [(per == v).sum() for v in values], color="tab:orange")
    ax_b.set(xlabel="N_opt", ylabel="number of objects", title="(b) N_opt histogram", xticks=values)
    for ax in (ax_a, ax_b):  # counts of glances and of objects: integer ticks
        ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    fig.tight_layout()
    fig.savefig(path, format="png", dpi=100)
    plt.close(fig)
