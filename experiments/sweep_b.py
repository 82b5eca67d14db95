"""The b-sweep: b in {0.05, 0.1, 0.25, 0.5, 0.75, 0.95} x 5 seeds in ONE compiled training function.

Each seed is pre-trained once, as run_training does (seeds vmapped, a host loop of jitted steps;
pre-training does not depend on b; through run_training's pre-training cache, --pretrain-cache); then
one compiled function trains --checkpoint-every epochs of every (b, seed) run per call (one `jax.vmap`
over (key, b) pairs; b is traced), called until the last epoch, the rows' states and metrics
checkpointed into --out-dir after each call (a sweep there resumes, one of other options is refused);
then one vmapped final evaluation of the last epoch's parameters (deterministic policy on every object,
stochastic `--final-eval-episodes` per object). Writes <results-dir>/sweep_b.json and sweep_b.png
(accuracy, average glances and reward against b, with the reward-optimal policy of
`hapticjax.optimal.reward_optimal`) and prints its wall time (compile and run separately). CPU by
default (`--platform default` lets jax pick a GPU).

`--no-share-pretrain` vmaps the whole `Trainer.train_fn` per (b, seed) instead, pre-training inside its
lax.scan, in one call without checkpoints: the same keys and updates and the same result up to float
rounding, but on XLA:CPU much slower (len(b) times the pre-training, and the scanned pre-training is
slower there than the host loop).

  python experiments/sweep_b.py                                  # the paper's budget, CPU
  python experiments/sweep_b.py --grid 7 --epochs 2 --episodes 50 --pretrain-sequences 40 --seeds 2 --b 0.1 0.5
  python experiments/sweep_b.py --merge A/sweep_b.json B/sweep_b.json T/table3.json   # rows run apart

`--merge` trains nothing: it joins sweeps run apart (and Table III's dynamic rows, the same training at
their b) into one sweep_b.json / sweep_b.png, after checking that they share every option but b
(experiments/sweep_merge.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.args import (  # noqa: E402
    Parser, RESULTS_DIR, add_budget_args, balancing_factor, budget_config, budget_meta, positive_int,
    writable_dir)
from experiments.provenance import describe_machine, provenance  # noqa: E402
from experiments.report import mean_sd, pm, write_json  # noqa: E402
from experiments.rundirs import PRETRAIN_CACHE, config_diff  # noqa: E402
from experiments.script import ExperimentError, run_main, select_platform, use_all_cpu_cores  # noqa: E402

SCRIPT = "sweep_b"
B_VALUES = (0.05, 0.1, 0.25, 0.5, 0.75, 0.95)


def build_parser() -> Parser:
    p = Parser(prog="experiments/sweep_b.py", description=__doc__.splitlines()[0])
    p.add_argument("--b", nargs="+", type=balancing_factor, default=list(B_VALUES), help="balancing factors")
    p.add_argument("--seq", choices=("lstm", "transformer"), default="lstm")
    add_budget_args(p)
    p.add_argument("--share-pretrain", action=argparse.BooleanOptionalAction, default=True,
                   help="pre-train each seed once (host loop) for all b (default); --no-share-pretrain: the whole "
                        "train_fn vmapped per (b, seed)")
    p.add_argument("--platform", choices=("cpu", "default"), default="cpu",
                   help="cpu (default) or jax's default backend")
    p.add_argument("--out-dir", default="runs/sweep_b",
                   help="checkpoints of the sweep (every --checkpoint-every epochs); a sweep there resumes")
    p.add_argument("--checkpoint-every", type=positive_int, default=10,
                   help="epochs per compiled call and checkpoint (default 10)")
    p.add_argument("--pretrain-cache", default=None,
                   help="pre-training cache directory (default <out-dir>/.pretrained; make sweep passes Table "
                        "III's, runs/table3/.pretrained, whose LSTM pre-training is this sweep's)")
    p.add_argument("--results-dir", default=str(RESULTS_DIR))
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                   help="train nothing: join the rows of these sweep_b.json files (and table3.json dynamic rows) "
                        "into one sweep (see above)")
    return p


def merge_main(args, argv) -> int:
    """--merge: one sweep_b.json and sweep_b.png from sweeps (and Table III dynamic rows) run apart."""
    from experiments.sweep_merge import merge, summary_line
    from hapticjax.world.objects import load_object_set

    results = writable_dir(args.results_dir, "--results-dir")
    sets = {}

    def object_set(name):   # loaded once per set, not once per row
        if name not in sets:
            sets[name] = load_object_set(name)
        return sets[name]

    def optimum_at(budget, b):
        objects = object_set(budget["objects"])
        opt = optimum_curve(objects, budget["n_max"], [b])[0]
        return dict(avg_reward=opt["expected_reward"], avg_glances=opt["expected_glances"], accuracy=opt["accuracy"])

    out = merge(args.merge, optimum_at, seq=args.seq, preset=args.preset or "default")
    budget = out["budget"]
    objects = object_set(budget["objects"])
    import numpy as np
    curve = optimum_curve(objects, budget["n_max"], np.linspace(0.01, 0.99, 99))
    meta = provenance(SCRIPT, argv)
    out = dict(meta, **out, optimum_curve=curve)
    for r in out["rows"]:
        print(summary_line(r) + f"  [{out['sources'][r['source']]['path']}]")
    write_json(results / "sweep_b.json", out)
    machines = sorted({describe_machine(s["machine"]) for s in out["sources"] if s.get("machine")})
    plot(out["rows"], curve, results / "sweep_b.png",
         f"b-sweep, {budget['seq']}, {budget['seeds']} seeds, {budget['epochs']} x {budget['episodes']} episodes, "
         f"grid {budget['grid']} (merged from {len(out['sources'])} runs; {'; '.join(machines)})")
    print(f"wrote {results / 'sweep_b.json'} and {results / 'sweep_b.png'}")
    return 0


def make_sweep(trainer, config):
    """The --no-share-pretrain function: (keys [R], b [R], table) -> (states [R], metrics [R, epochs]),
    jax.vmap(train_fn), pre-training inside its lax.scan; b-major rows (row = ib * S + s)."""
    from hapticjax.train import vmap_seeds
    return vmap_seeds(trainer.train_fn, (0, 0, None))


def make_chunk(trainer, config):
    """The shared-pre-training function: (states [R], training keys [R], b [R], table, first epoch, length)
    -> (states [R], metrics [R, length]): `length` epochs (static) of every (b, seed) row in one lax.scan,
    train_fn's own epoch steps and keys. Called once per --checkpoint-every epochs, one compilation."""
    import jax
    import jax.numpy as jnp
    from hapticjax.train import b_at, epoch_key, vmap_seeds

    epoch = vmap_seeds(trainer.epoch_fn, (0, 0, 0, None))

    def chunk(state, k_rows, b_rows, table, first, length):
        def one(s, e):
            return epoch(s, jax.vmap(epoch_key, (0, None))(k_rows, e), b_at(config.train, b_rows, e), table)
        state, metrics = jax.lax.scan(one, state, first + jnp.arange(length))
        return state, jax.tree.map(lambda m: jnp.moveaxis(m, 0, 1), metrics)   # [R, length]
    return jax.jit(chunk, static_argnames="length")


EVAL_ONLY = ("eval_episodes", "final_eval_episodes")   # train options the checkpointed training ignores


def sweep_identity(args, config, bs) -> dict:
    """What a sweep directory holds a checkpoint of: resuming needs all of it to match (the evaluation
    options aside: a finished sweep may be re-evaluated with more final-evaluation episodes)."""
    return dict(config=config.to_dict(), b=list(bs), seq=args.seq)


def _comparable(identity: dict) -> dict:
    identity = json.loads(json.dumps(identity))
    if isinstance(identity.get("config"), dict):   # a sweep.json written before a field existed: its value then
        from hapticjax.config import Config, ConfigError
        try:
            identity["config"] = Config.from_dict(identity["config"]).to_dict()
        except ConfigError:
            pass
    for k in EVAL_ONLY:
        identity.get("config", {}).get("train", {}).pop(k, None)
    return identity


def open_sweep_dir(out_dir: Path, identity: dict) -> None:
    """Refuse a directory whose checkpoints are of a sweep with other options (say which); else record
    this sweep's identity (a directory without checkpoints, e.g. killed during pre-training, is taken)."""
    from hapticjax import checkpoint as ckpt
    from hapticjax.config import changed_default_hint

    path = out_dir / "sweep.json"
    has_checkpoint = ckpt.checkpoint_dir(out_dir).is_dir() and any(
        p.name.isdigit() for p in ckpt.checkpoint_dir(out_dir).iterdir())
    if has_checkpoint and not path.exists():
        raise ExperimentError(f"{out_dir} holds sweep checkpoints without their sweep.json; "
                              f"delete it or choose another --out-dir")
    if has_checkpoint:
        old, new = _comparable(json.loads(path.read_text())), _comparable(identity)
        if old != new:
            diff = "; ".join(config_diff(old, new))
            raise ExperimentError(f"{out_dir} holds a sweep with other options ({diff}); "
                                  f"delete it or choose another --out-dir"
                                  + changed_default_hint(old.get("config", {}), new.get("config", {})))
    path.write_text(json.dumps(identity, indent=2) + "\n")


def train_shared(trainer, config, table, bs, out_dir: Path, every: int, quiet: bool,
                 pretrain_cache=None) -> tuple[dict, dict]:
    """Pre-train each seed once, then train every (b, seed) row `every` epochs per call, checkpointing
    the rows' states and metrics so far into out_dir after each call; a checkpoint there is resumed.
    Returns (the sweep state: rows' TrainStates, metrics [R, epochs], per-epoch seconds, pre-training
    seconds), timing of this invocation."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from hapticjax import checkpoint as ckpt
    from hapticjax.run import seed_keys

    nb, ns, epochs = len(bs), config.seeds, config.train.epochs
    _, k_train, _ = seed_keys(config)
    k_rows = jnp.tile(k_train, (nb,) + (1,) * (k_train.ndim - 1))                 # [B * S], b-major
    b_rows = jnp.repeat(jnp.asarray(bs, jnp.float32), ns)
    chunk = make_chunk(trainer, config)
    mngr = ckpt.manager(out_dir)
    timing = dict(pretrain_s=0.0, compile_s=0.0, train_s=0.0)
    if ckpt.latest_step(mngr) is None:
        t0 = time.perf_counter()
        state0, _ = pretrained(trainer, config, table, pretrain_cache, progress=not quiet)
        timing["pretrain_s"] = time.perf_counter() - t0
        rows = jax.tree.map(lambda x: jnp.broadcast_to(x, (nb,) + x.shape).reshape((-1,) + x.shape[1:]), state0)
    else:
        rows = jax.tree.map(lambda x: jnp.zeros((nb * x.shape[0],) + x.shape[1:], x.dtype),
                            pretrained_shape(trainer, config, table))   # the template restored into
    m_shape = jax.eval_shape(lambda s: chunk(s, k_rows, b_rows, table, jnp.int32(0), length=1)[1], rows)
    sweep = dict(state=rows, metrics=jax.tree.map(lambda m: np.zeros((m.shape[0], epochs), m.dtype), m_shape),
                 seconds=np.zeros(epochs, np.float32), pretrain_s=np.array(timing["pretrain_s"], np.float32),
                 done=np.array(0, np.int32))
    if ckpt.latest_step(mngr) is not None:
        sweep, done = ckpt.restore(mngr, sweep)
        sweep = dict(sweep, metrics=jax.tree.map(np.asarray, sweep["metrics"]), seconds=np.asarray(sweep["seconds"]))
        if not quiet:
            print(f"resuming {out_dir} at epoch {done}/{epochs}", flush=True)
    done = int(sweep["done"])
    compiled = {}
    while done < epochs:
        length = min(every, epochs - done)
        if length not in compiled:
            t0 = time.perf_counter()
            compiled[length] = chunk.lower(sweep["state"], k_rows, b_rows, table, jnp.int32(done),
                                           length=length).compile()
            timing["compile_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        state, m = compiled[length](sweep["state"], k_rows, b_rows, table, jnp.int32(done))
        m = jax.device_get(m)
        dt = time.perf_counter() - t0
        timing["train_s"] += dt
        metrics = jax.tree.map(np.array, sweep["metrics"])
        for k in metrics:
            metrics[k][:, done:done + length] = m[k]
        seconds = sweep["seconds"].copy()
        seconds[done:done + length] = dt / length
        done += length
        sweep = dict(state=state, metrics=metrics, seconds=seconds, pretrain_s=sweep["pretrain_s"],
                     done=np.array(done, np.int32))
        ckpt.save(mngr, done, sweep)
        if not quiet:
            acc, gl = np.asarray(m["accuracy"])[:, -1], np.asarray(m["glances"])[:, -1]
            print(f"epoch {done}/{epochs}: {dt / length:.2f} s/epoch for {nb * ns} runs; training accuracy "
                  f"{100 * acc.mean():.1f} % ({100 * acc.min():.1f}-{100 * acc.max():.1f}), glances "
                  f"{gl.mean():.2f} ({gl.min():.2f}-{gl.max():.2f})", flush=True)
    return sweep, timing


def pretrained_shape(trainer, config, table):
    """The shapes of `pretrained`'s state (no pre-training run): the template a checkpoint restores into."""
    import jax
    from hapticjax.run import seed_keys
    from hapticjax.train import TrainState

    k_init, _, _ = seed_keys(config)
    params, _ = jax.eval_shape(jax.vmap(trainer.fresh_params_fn, in_axes=(0, None)), k_init, table)
    return jax.eval_shape(lambda p: TrainState(params=p, opt_state=jax.vmap(trainer.tx.init)(p)), params)


def pretrained(trainer, config, table, cache=None, progress: bool = False):
    """Each seed's state after pre-training, as run_training makes it (seeds vmapped, the pre-training a
    host loop of jitted steps: the same updates as train_fn's scan, faster on XLA:CPU), from the
    pre-training cache `cache` when it holds it (run.pretrain_cached: Table III's runs share theirs)."""
    import jax
    from hapticjax.run import pretrain_cached, seed_keys
    from hapticjax.train import TrainState

    k_init, k_train, _ = seed_keys(config)
    params, k_pre = jax.jit(jax.vmap(trainer.fresh_params_fn, in_axes=(0, None)))(k_init, table)
    params, _ = pretrain_cached(trainer, k_pre, params, table, config, cache, progress)
    state = TrainState(params=params, opt_state=jax.vmap(trainer.tx.init)(params))
    return jax.block_until_ready(state), k_train


def optimum_curve(features, n_max: int, bs):
    from hapticjax import optimal
    out = []
    for b in bs:
        r = optimal.reward_optimal(features, optimal.penalty(float(b), n_max), n_max)
        out.append(dict(b=float(b), expected_reward=r.expected_reward, expected_glances=r.expected_glances,
                        accuracy=r.accuracy))
    return out


def plot(rows, curve, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    b = np.asarray([r["b"] for r in rows])
    cb = np.asarray([c["b"] for c in curve])
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, key, ckey, scale, label in ((axes[0], "accuracy", "accuracy", 100.0, "accuracy (%)"),
                                        (axes[1], "avg_glances", "expected_glances", 1.0, "average glances"),
                                        (axes[2], "avg_reward", "expected_reward", 1.0, "average reward")):
        mean = scale * np.asarray([r[key]["mean"] for r in rows])
        sd = scale * np.asarray([r[key]["sd"] for r in rows])
        ax.errorbar(b, mean, yerr=sd, marker="o", capsize=3, label="learned (final epoch, mean ± sd over seeds)")
        for r in rows:
            ax.scatter([r["b"]] * len(r["per_seed"][key]), scale * np.asarray(r["per_seed"][key]),
                       s=8, c="tab:blue", alpha=0.4)
        ax.plot(cb, scale * np.asarray([c[ckey] for c in curve]), "k--", lw=1, label="reward-optimal policy")
        ax.set(xlabel="balancing factor b", ylabel=label)
        ax.grid(alpha=0.3)
    axes[2].legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    if args.merge:
        return merge_main(args, argv)
    bs = sorted(set(args.b))
    config = budget_config(args, seq=args.seq, b=bs[0])   # b is traced; config.env.b is not used
    results = writable_dir(args.results_dir, "--results-dir")
    select_platform(args.platform)

    import jax
    import jax.numpy as jnp
    import numpy as np
    from hapticjax.evaluate import make_evaluate
    from hapticjax.run import FINAL_EVAL_INDEX, seed_keys
    from hapticjax.table import load_or_build_table
    from hapticjax.train import epoch_key, make_train, vmap_seeds
    from hapticjax.world.objects import load_object_set

    objects = load_object_set(args.objects)
    if objects.kind != "composite":
        raise ExperimentError("--objects: the reward optimum needs an object set of feature tuples")
    meta = provenance(SCRIPT, argv)
    t_start = time.perf_counter()
    table = load_or_build_table(objects, args.grid, progress=not args.quiet)
    t_table = time.perf_counter() - t_start

    trainer = make_train(config, table)
    nb, ns = len(bs), config.seeds
    _, _, k_eval = seed_keys(config)
    b_rows = jnp.repeat(jnp.asarray(bs, jnp.float32), ns)
    eval_keys = jax.vmap(epoch_key, (0, None))(jnp.tile(k_eval, (nb, 1)), FINAL_EVAL_INDEX)
    print(f"sweep: {nb} b x {ns} seeds = {nb * ns} runs in one compiled function on "
          f"{describe_machine(meta['machine'])}", flush=True)
    if args.share_pretrain:
        out_dir = writable_dir(args.out_dir, "--out-dir")
        open_sweep_dir(out_dir, sweep_identity(args, config, bs))
        sweep, timing = train_shared(trainer, config, table, bs, out_dir, args.checkpoint_every, args.quiet,
                                     pretrain_cache=args.pretrain_cache or out_dir / PRETRAIN_CACHE)
        params, metrics = sweep["state"].params, sweep["metrics"]
        train_total = float(np.sum(sweep["seconds"]))
        pretrain_total = float(sweep["pretrain_s"])
    else:
        run_keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(ns) + config.seed)   # train_fn splits them
        train_args = (jnp.tile(run_keys, (nb, 1)), b_rows, table)                # b-major: row = ib * S + s
        t0 = time.perf_counter()
        compiled = jax.jit(make_sweep(trainer, config)).lower(*train_args).compile()
        timing = dict(pretrain_s=0.0, compile_s=time.perf_counter() - t0)
        t0 = time.perf_counter()
        state, metrics = jax.block_until_ready(compiled(*train_args))
        timing["train_s"] = time.perf_counter() - t0
        params, train_total, pretrain_total = state.params, timing["train_s"], 0.0
    t0 = time.perf_counter()
    evaluate = make_evaluate(config, table, trainer.model, config.train.final_eval_episodes)
    ev = jax.jit(vmap_seeds(evaluate, (0, 0, 0, None)))(params, eval_keys, b_rows, table)
    ev, metrics = jax.device_get((ev, metrics))
    t_eval = time.perf_counter() - t0
    wall = time.perf_counter() - t_start
    if not np.all(np.asarray(metrics["loss_finite"])):
        bad = sorted({(bs[i // ns], config.seed + i % ns) for i in np.flatnonzero(~np.asarray(metrics["loss_finite"]).all(1))})
        print(f"warning: non-finite loss in (b, seed) {bad}", file=sys.stderr)

    curve = optimum_curve(objects, args.n_max, np.linspace(0.01, 0.99, 99))
    rows = []
    det, sto = ev["deterministic"], ev["stochastic"]
    for ib, b in enumerate(bs):
        sl = slice(ib * ns, (ib + 1) * ns)
        per_seed = {k: np.asarray(det[k])[sl].tolist() for k in ("accuracy", "avg_glances", "avg_reward")}
        opt = optimum_curve(objects, args.n_max, [b])[0]
        rows.append(dict(
            b=b, penalty=-2.0 * b / args.n_max, seeds=ns,
            **{k: mean_sd(v) for k, v in per_seed.items()}, per_seed=per_seed,
            stochastic={k: mean_sd(np.asarray(sto[k])[sl]) for k in ("accuracy", "avg_glances", "avg_reward")},
            optimum=dict(avg_reward=opt["expected_reward"], avg_glances=opt["expected_glances"],
                         accuracy=opt["accuracy"]),
            training_curve={k: np.asarray(metrics[k])[sl].mean(0).tolist() for k in ("accuracy", "glances", "reward")},
            loss_finite=bool(np.all(np.asarray(metrics["loss_finite"])[sl]))))
        r = rows[-1]
        print(f"b = {b:<5} acc {pm(r['accuracy'], 100, 1, ' %')}  N {pm(r['avg_glances'])} "
              f"(opt {opt['expected_glances']:.3f})  R {pm(r['avg_reward'], digits=3)} "
              f"(opt {opt['expected_reward']:.3f})", flush=True)
    # this invocation's times; the *_total_s span every invocation of a resumed sweep
    timing = dict(wall_s=round(wall, 2), table_s=round(t_table, 2), pretrain_s=round(timing["pretrain_s"], 2),
                  compile_s=round(timing["compile_s"], 2), train_s=round(timing["train_s"], 2),
                  eval_s=round(t_eval, 2), pretrain_total_s=round(pretrain_total, 2),
                  train_total_s=round(train_total, 2))
    out = dict(meta, budget=dict(budget_meta(args, config), seq=args.seq, b=bs, share_pretrain=args.share_pretrain,
                                 runs=nb * ns), timing=timing, rows=rows, optimum_curve=curve,
               config=config.to_dict())   # env.b: the first row's; each row trains at its own b
    write_json(results / "sweep_b.json", out)
    plot(rows, curve, results / "sweep_b.png",
         f"b-sweep, {args.seq}, {ns} seeds, {args.epochs} x {args.episodes} episodes, grid {args.grid} "
         f"({meta['machine']['platform']}; over all invocations: pre-training {pretrain_total:.0f} s, "
         f"training {train_total:.0f} s)")
    print(f"wall time {wall:.1f} s (table {t_table:.1f} s, "
          + (f"shared pre-training {timing['pretrain_s']:.1f} s, " if args.share_pretrain else "")
          + f"compile {timing['compile_s']:.1f} s, train {timing['train_s']:.1f} s, eval {t_eval:.1f} s); "
          f"training over all invocations {train_total:.1f} s, pre-training {pretrain_total:.1f} s; "
          f"wrote {results / 'sweep_b.json'} and {results / 'sweep_b.png'}")
    return 0


if __name__ == "__main__":
    use_all_cpu_cores()
    sys.exit(run_main("sweep_b", main, None))
