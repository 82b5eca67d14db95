"""Throughput of the real training function: episodes per second, compile time apart.

For each (sequence model, rollout, batch) the benchmark builds the same `Trainer` that `hapticjax train`
uses and times `epoch_fn` (rollouts + losses + backward + Adam, `updates` sequential updates of `batch`
episodes or stream slots), and a rollout-only function (the same rollout, no gradient). Compilation is
timed apart (ahead-of-time lower + compile), one warm-up call is excluded, and `repeats` timed calls
give the median and the spread. In stream mode episodes are counted as the rollout completes them
(stream.py), so episodes/s is comparable between the two rollouts.

Episodes/s depends on the parameters: a policy that stops early makes short episodes (and, in stream
mode, more of them per update). So every row says which parameters it ran (`params`: "untrained", the
fresh initialisation with no pre-training; "pretrained", after a short classifier pre-training;
"run", one seed's final parameters of a trained run directory) and how long its episodes were:
`mean_glances` per episode and `glance_steps_per_s` (episodes x mean glances per second), measured from
the timed updates' own metrics; `computed_glances_per_call` is what the compiled call embeds (masked
steps of finished episodes and discarded stream episodes included).

`profile` breaks one update down by stage (embedding, sequence model, whole update), for the "where
does the time go" question. Each row's `model_flops_per_call` is its computed glances times the
forward + backward FLOPs of one glance's embedding and sequence-model step (`step_flops`: XLA's count
of loop-free programs; the epoch's own count would miss its loops' trips); the fraction of peak uses
the device's nominal peak (`PEAK_FLOPS`, or the CPU's from its clock and AVX width).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import time
from importlib import metadata

import jax
import jax.numpy as jnp
import numpy as np

from hapticjax import env as env_lib
from hapticjax import stream
from hapticjax.config import Config, PretrainConfig
from hapticjax.networks import HapticModel, init_params
from hapticjax.pretrain import run_host_loop
from hapticjax.table import GlanceTable
from hapticjax.train import make_train, rollout, vmap_seeds

# Nominal dense float32 peaks (no tensor cores: XLA runs these f32 convolutions and small matmuls on
# CUDA cores unless TF32 is allowed, which jax does by default for matmuls -> both are listed).
PEAK_FLOPS = {"H100": {"fp32": 67e12, "tf32": 494.7e12}, "H200": {"fp32": 67e12, "tf32": 494.7e12}}


def versions() -> dict:
    out = {}
    for pkg in ("jax", "jaxlib", "flax", "optax", "mujoco", "mujoco-mjx"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def device_info() -> dict:
    dev = jax.devices()[0]
    return dict(backend=jax.default_backend(), device=getattr(dev, "device_kind", str(dev)),
                devices=jax.device_count(), cpu=platform.processor() or platform.machine(),
                cpu_cores=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count())


def cpu_peak_flops() -> float | None:
    """cores x max clock x 32 f32 FLOP/cycle (2 AVX2/AVX-512-256 FMA units x 8 lanes x 2)."""
    try:
        mhz = max(float(l.split(":")[1]) for l in open("/proc/cpuinfo") if l.startswith("cpu MHz"))
    except (OSError, ValueError):
        return None
    flags = open("/proc/cpuinfo").read()
    lanes = 16 if " avx512f" in flags else 8
    return device_info()["cpu_cores"] * mhz * 1e6 * 2 * lanes * 2


def peak_flops() -> dict | None:
    info = device_info()
    if info["backend"] == "cpu":
        p = cpu_peak_flops()
        return None if p is None else {"fp32": p}
    for name, peaks in PEAK_FLOPS.items():
        if name in info["device"]:
            return {k: v * info["devices"] for k, v in peaks.items()}
    return None


def _time(fn, args, repeats: int):
    """(compile s, median call s, spread (max - min) s, last output, compiled) of `fn` jitted ahead of
    time."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(*args))                       # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t)
    return compile_s, statistics.median(times), max(times) - min(times), out, compiled


def bench_config(seq: str, rollout_mode: str, batch: int, updates: int, base: Config = Config()) -> Config:
    train = dataclasses.replace(base.train, batch_size=batch, episodes=batch * updates, rollout=rollout_mode)
    return dataclasses.replace(base, model=dataclasses.replace(base.model, seq=seq), train=train,
                               pretrain=PretrainConfig(epochs=0))


PARAM_SOURCES = ("untrained", "pretrained")   # or a trained run's directory ("run")
PRETRAIN_SEQUENCES = 1000                     # per object, for "pretrained" (the paper's: 10,000)


def pretrained_params(table: GlanceTable, seq: str, base: Config = Config(),
                      sequences_per_object: int = PRETRAIN_SEQUENCES) -> tuple[object, dict]:
    """(params, what was run) after the classifier pre-training of `base` with `sequences_per_object`
    (seed base.seed, the host loop `hapticjax train` uses), so the benchmark's policy sees a classifier
    that works, as training does from its first epoch."""
    config = dataclasses.replace(base, model=dataclasses.replace(base.model, seq=seq), pretrain=dataclasses.replace(
        base.pretrain, sequences_per_object=sequences_per_object))
    trainer = make_train(config, table)
    t0 = time.perf_counter()
    params, k_pre = jax.jit(trainer.fresh_params_fn)(jax.random.PRNGKey(config.seed), table)
    params, metrics = run_host_loop(trainer.pretrainer, k_pre, params, table)
    params = jax.block_until_ready(params)
    acc = np.asarray(metrics["accuracy_per_length"]).tolist()
    return params, dict(seq=seq, sequences_per_object=sequences_per_object, seconds=round(time.perf_counter() - t0, 2),
                        heldout_accuracy_per_length={str(config.pretrain.min_len + i): round(a, 4)
                                                     for i, a in enumerate(acc)})


def bench_one(table: GlanceTable, seq: str, rollout_mode: str, batch: int, *, updates: int = 4,
              repeats: int = 5, base: Config = Config(), params=None, params_source: str = "untrained") -> dict:
    """One row. `params`: the parameters the timed calls start from (None: the fresh initialisation,
    `params_source` "untrained"); every timed call starts from the same state."""
    config = bench_config(seq, rollout_mode, batch, updates, base)
    trainer = make_train(config, table)
    key = jax.random.PRNGKey(0)
    state, _ = trainer.init(key)
    if params is not None:
        params = jax.tree.map(jnp.asarray, params)
        state = state.replace(params=params, opt_state=trainer.tx.init(params))
    b = jnp.float32(config.env.b)
    c_train, t_train, s_train, (_, m), _ = _time(trainer.epoch_fn, (state, key, b, table), repeats)
    episodes = float(m["episodes"])
    glance_steps = float(m["glances"] * m["episodes"])     # per-update glances weighted by episodes, summed

    horizon = config.env.horizon
    model = trainer.model
    stream_steps = config.train.steps_of_stream(horizon)

    def roll(params, key, b, table):
        """(episodes, glances) of `updates` rollouts without gradients."""
        env_params = env_lib.make_params(config.env, b)
        def one(k):
            if rollout_mode == "stream":
                stats = stream.episode_stats(stream.rollout(model, params, k, env_params, table, batch,
                                                            stream_steps, horizon))
                return stats["episodes"], stats["episodes"] * stats["glances"]
            traj = rollout(model, params, k, env_params, table, batch, horizon)
            return jnp.float32(traj.live.shape[1]), jnp.sum(traj.live & ~traj.stopped).astype(jnp.float32)
        n, g = jax.lax.map(one, jax.random.split(key, updates))
        return n.sum(), g.sum()

    c_roll, t_roll, s_roll, (n_roll, g_roll), _ = _time(roll, (state.params, key, b, table), repeats)
    n_roll, g_roll = float(n_roll), float(g_roll)
    computed = batch * updates * (stream_steps if rollout_mode == "stream" else horizon)
    per_step = step_flops(model, state.params, table, batch, config.model.hidden, horizon)
    flops = computed * (per_step["embedding"] + per_step["sequence_model"])
    return dict(seq=seq, rollout=rollout_mode, batch=batch, updates=updates, params=params_source,
                episodes_per_call=episodes, train_episodes_per_s=round(episodes / t_train, 1),
                mean_glances=round(glance_steps / max(episodes, 1.0), 4), glance_steps_per_call=glance_steps,
                glance_steps_per_s=round(glance_steps / t_train, 1), computed_glances_per_call=computed,
                train_spread_s=round(s_train, 5), train_call_s=round(t_train, 5),
                rollout_episodes_per_s=round(n_roll / t_roll, 1),
                rollout_mean_glances=round(g_roll / max(n_roll, 1.0), 4),
                rollout_glance_steps_per_s=round(g_roll / t_roll, 1), rollout_spread_s=round(s_roll, 5),
                compile_s=round(c_train, 2), rollout_compile_s=round(c_roll, 2),
                flops_per_computed_glance=per_step, model_flops_per_call=flops,
                model_flop_per_s=round(flops / t_train, 1))


def _flops(fn, *args) -> float:
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", 0.0)) if cost else 0.0


def step_flops(model: HapticModel, params, table: GlanceTable, batch: int, hidden: int, horizon: int) -> dict:
    """Forward + backward FLOPs per computed glance: the embedding of one pressure image and one step of
    the sequence model, from XLA's cost analysis of loop-free programs over `batch` glances. Not the
    epoch's own cost analysis: XLA counts a loop's body once whatever its trip count, so an epoch (a scan
    over updates of scans over decision steps) reported one step of one update: 1/10 of its work for one
    episodic update, 1/176 for four stream updates of 44 steps (docs/performance.md).
    The heads, the losses and Adam are left out, so the row's count is a lower bound."""
    pressure = jnp.zeros((1, batch) + table.pressure.shape[-2:], jnp.float32)
    pose = jnp.zeros((1, batch, table.pose.shape[-1]), jnp.float32)
    embed = lambda p: model.apply({"params": p}, pressure, pose, method=HapticModel.embed).sum()
    carry, _ = model.apply({"params": params}, (batch,), horizon + 2, method=HapticModel.begin)
    g = jnp.zeros((batch, hidden), jnp.float32)
    advance = lambda p, c: model.apply({"params": p}, c, g, method=HapticModel.advance)[1].sum()
    return dict(embedding=_flops(jax.grad(embed), params) / batch,
                sequence_model=_flops(jax.grad(advance), params, carry) / batch)


def profile(table: GlanceTable, seq: str, batch: int, *, repeats: int = 5, base: Config = Config()) -> dict:
    """Forward + backward time of the embedding and of the sequence model alone on one episodic update's
    worth of inputs (batch x (N_max + 1) steps), against the whole update."""
    config = bench_config(seq, "episodes", batch, 1, base)
    trainer = make_train(config, table)
    model: HapticModel = trainer.model
    params = init_params(model, jax.random.PRNGKey(0), table.pressure.shape[-2:], table.pose.shape[-1])
    steps = config.env.horizon + 1
    pressure = jnp.asarray(np.random.default_rng(0).random((steps, batch) + table.pressure.shape[-2:]), jnp.float32)
    pose = jnp.zeros((steps, batch, table.pose.shape[-1]), jnp.float32)

    def embed_loss(params, pressure, pose):
        return model.apply({"params": params}, pressure, pose, method=HapticModel.embed).sum()

    def seq_loss(params, g):
        carry, h = model.apply({"params": params}, (batch,), steps + 1, method=HapticModel.begin)
        def body(c, g_t):
            c, h = model.apply({"params": params}, c, g_t, method=HapticModel.advance)
            return c, h.sum()
        return jax.lax.scan(body, carry, g)[1].sum()

    g = jnp.zeros((steps, batch, config.model.hidden), jnp.float32)
    out = {}
    for name, fn, args in (("embedding", jax.grad(embed_loss), (params, pressure, pose)),
                           ("sequence_model", jax.grad(seq_loss), (params, g))):
        c, t, s, _, _ = _time(fn, args, repeats)
        out[f"{name}_s"] = round(t, 5)
    key = jax.random.PRNGKey(0)
    state, _ = trainer.init(key)
    _, t, _, _, _ = _time(trainer.epoch_fn, (state, key, jnp.float32(0.25), table), repeats)
    out["update_s"] = round(t, 5)
    out["other_s"] = round(max(t - out["embedding_s"] - out["sequence_model_s"], 0.0), 5)
    return dict(seq=seq, batch=batch, steps=steps, **out)


def run_params(run, table, seqs, seed_index: int = 0) -> tuple[dict, dict]:
    """({seq: params}, the report's `params` description) of a trained run (`run.SavedRun`): seed
    `seed_index`'s parameters of its latest checkpoint, and its final evaluation where eval.json has it."""
    from hapticjax.run import final_params  # noqa: PLC0415

    if tuple(seqs) != (run.config.model.seq,):
        raise ValueError(f"{run.path} trained a {run.config.model.seq} model, not {', '.join(seqs)}")
    info = dict(source="run", path=str(run.path), epoch=run.epoch, epochs=run.config.train.epochs,
                seed_index=seed_index, seq=run.config.model.seq, final_deterministic=None, final_stochastic=None)
    final = (run.eval or {}).get("final_epoch") if run.epoch == run.config.train.epochs else None
    if final and len(final.get("seeds", [])) > seed_index:
        one = final["seeds"][seed_index]
        pick = lambda d: {k: d[k] for k in ("accuracy", "avg_glances", "avg_reward")}
        info.update(final_deterministic=pick(one), final_stochastic=pick(one["stochastic"]))
    return {run.config.model.seq: final_params(run, table, seed_index)}, info


def run_bench(table: GlanceTable, seqs=("lstm", "transformer"), batches=(256, 1024, 4096),
              rollouts=("episodes", "stream"), *, updates: int = 4, repeats: int = 5,
              table_bench: dict | None = None, do_profile: bool = True, progress=None,
              params="untrained", base: Config = Config(), pretrain_sequences: int = PRETRAIN_SEQUENCES) -> dict:
    """The bench report. `params`: "untrained", "pretrained" (pretrained_params per sequence model, with
    `pretrain_sequences` per object) or a trained run (`run.SavedRun`, whose config is then the base)."""
    if params == "untrained":
        by_seq, info = {}, dict(source="untrained", description="the fresh initialisation, no pre-training")
    elif params == "pretrained":
        by_seq, runs = {}, []
        for seq in seqs:
            by_seq[seq], one = pretrained_params(table, seq, base, pretrain_sequences)
            runs.append(one)
        info = dict(source="pretrained", sequences_per_object=pretrain_sequences, pretraining=runs,
                    description=f"the fresh initialisation after classifier pre-training on {pretrain_sequences} "
                                "random glance sequences per object")
    elif isinstance(params, str):
        raise ValueError(f"params: {params!r}; use {', '.join(PARAM_SOURCES)} or a run")
    else:
        base = params.config
        by_seq, info = run_params(params, table, seqs)
    source = info["source"]
    results, skipped = [], []
    for seq in seqs:
        for mode in rollouts:
            oom = None
            for batch in sorted(batches):
                if oom is None:
                    try:
                        r = bench_one(table, seq, mode, batch, updates=updates, repeats=repeats, base=base,
                                      params=by_seq.get(seq), params_source=source)
                    except jax.errors.JaxRuntimeError as e:   # a batch too big for the device: say so, go on
                        if not _out_of_memory(e):
                            raise
                        oom = batch
                        r = dict(seq=seq, rollout=mode, batch=batch,
                                 error="out of device memory: " + str(e).splitlines()[0][:160])
                else:                                         # larger than one that did not fit
                    r = dict(seq=seq, rollout=mode, batch=batch, error=f"not run: batch {oom} did not fit")
                (skipped if "error" in r else results).append(r)
                if progress:
                    progress(r)
    peaks = peak_flops()
    for r in results:
        if peaks:
            r["fraction_of_peak"] = {k: round(r["model_flop_per_s"] / v, 5) for k, v in peaks.items()}
    out = dict(**device_info(), versions=versions(), x64=bool(jax.config.jax_enable_x64),
               peak_flops=peaks, params=info, results=results, skipped=skipped,
               table_rollouts_per_s=None if table_bench is None else table_bench["rollouts_per_s"],
               table_bench=table_bench)
    if do_profile:
        out["profile"] = []
        for seq in seqs:   # at that model's best episodic batch (else the smallest asked)
            best = max((r for r in results if r["rollout"] == "episodes" and r["seq"] == seq),
                       key=lambda r: r["train_episodes_per_s"], default=None)
            batch = best["batch"] if best else min(batches)
            try:
                out["profile"].append(profile(table, seq, batch, repeats=repeats, base=base))
            except jax.errors.JaxRuntimeError as e:
                if not _out_of_memory(e):
                    raise
                skipped.append(dict(seq=seq, rollout="profile", batch=batch,
                                    error="out of device memory: " + str(e).splitlines()[0][:160]))
    return out


def _out_of_memory(e: Exception) -> bool:
    """XLA's allocator says RESOURCE_EXHAUSTED; cuBLAS/cuDNN workspaces may say "out of memory"."""
    msg = str(e)
    return "RESOURCE_EXHAUSTED" in msg or "out of memory" in msg.lower()


def describe_params(info: dict) -> str:
    """One line: which parameters the rows ran."""
    if info["source"] == "run":
        line = f"run {info['path']} (epoch {info['epoch']} of {info['epochs']}, seed index {info['seed_index']})"
        det, sto = info.get("final_deterministic"), info.get("final_stochastic")
        if det:
            line += (f"; its final evaluation: deterministic {100 * det['accuracy']:.1f} %, {det['avg_glances']:.2f} "
                     f"glances; stochastic {sto['avg_glances']:.2f} glances")
        return line
    if info["source"] == "pretrained":
        return (f"pretrained ({info['sequences_per_object']} sequences per object; "
                + ", ".join(f"{p['seq']} {p['seconds']:.0f} s" for p in info["pretraining"]) + ")")
    return f"untrained ({info.get('description', 'the fresh initialisation')}: episodes are not those training sees)"


def format_bench(report: dict) -> str:
    lines = [f"backend {report['backend']} · {report['device']} × {report['devices']} · "
             f"jax {report['versions']['jax']} · flax {report['versions']['flax']}",
             "params: " + describe_params(report.get("params") or dict(source="untrained")),
             f"{'seq':<12}{'rollout':<10}{'batch':>7}{'params':>12}{'train eps/s':>14}{'glances':>9}"
             f"{'glance steps/s':>16}{'rollout eps/s':>15}{'glances':>9}{'compile s':>11}{'model GFLOP/s':>15}"]
    for r in report["results"]:
        peak = (r.get("fraction_of_peak") or {}).get("fp32")
        lines.append(f"{r['seq']:<12}{r['rollout']:<10}{r['batch']:>7}{r['params']:>12}"
                     f"{r['train_episodes_per_s']:>14,.0f}{r['mean_glances']:>9.2f}{r['glance_steps_per_s']:>16,.0f}"
                     f"{r['rollout_episodes_per_s']:>15,.0f}{r['rollout_mean_glances']:>9.2f}{r['compile_s']:>11.1f}"
                     f"{r['model_flop_per_s'] / 1e9:>9.2f}" + (f" ({100 * peak:.1f} % of fp32 peak)" if peak else ""))
    for r in report.get("skipped", []):
        lines.append(f"{r['seq']:<12}{r['rollout']:<10}{r['batch']:>7}  {r['error']}")
    if report.get("table_rollouts_per_s"):
        tb = report["table_bench"]
        lines.append(f"table build: {report['table_rollouts_per_s']:,.0f} rollouts/s (grid {tb['grid']}, "
                     f"{tb['rollouts']} rollouts, compile+first chunk {tb['compile_and_first_chunk_s']} s)")
    for p in report.get("profile", []):
        lines.append(f"profile {p['seq']} batch {p['batch']}: update {p['update_s'] * 1e3:.1f} ms = embedding "
                     f"{p['embedding_s'] * 1e3:.1f} + sequence model {p['sequence_model_s'] * 1e3:.1f} + rest "
                     f"{p['other_s'] * 1e3:.1f} (fwd+bwd over {p['steps']} steps)")
    return "\n".join(lines)


def full_run(table: GlanceTable, config: Config, seeds: int = 1) -> dict:
    """One whole run of `config` (pre-training + all epochs, `seeds` vmapped) as the single compiled
    `train_fn`, timed apart from its compilation, then the final deterministic evaluation: the
    "paper budget in seconds" figure, with its learning result beside it."""
    from hapticjax.evaluate import make_evaluate  # noqa: PLC0415

    trainer = make_train(config, table)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(seeds) + config.seed)
    b = jnp.float32(config.env.b)
    fn = vmap_seeds(trainer.train_fn, (0, None, None))
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(keys, b, table).compile()
    compile_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    state, metrics = jax.block_until_ready(compiled(keys, b, table))
    train_s = time.perf_counter() - t1
    evaluate = jax.jit(vmap_seeds(make_evaluate(config, table, trainer.model), (0, 0, None, None)))
    ev = jax.device_get(evaluate(state.params, keys, b, table))["deterministic"]
    episodes = float(np.sum(metrics["episodes"]))
    return dict(seq=config.model.seq, rollout=config.train.rollout, batch=config.train.batch_size,
                lr=config.train.lr, epochs=config.train.epochs, episodes_per_epoch=config.train.episodes,
                pretrain_sequences_per_object=config.pretrain.sequences_per_object, seeds=seeds,
                compile_s=round(compile_s, 2), train_s_compile_excluded=round(train_s, 3),
                episodes=episodes, episodes_per_s=round(episodes / train_s, 1),
                accuracy=np.asarray(ev["accuracy"]).tolist(), avg_glances=np.asarray(ev["avg_glances"]).tolist(),
                avg_reward=np.asarray(ev["avg_reward"]).tolist())
