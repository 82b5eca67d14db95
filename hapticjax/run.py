"""A training run on disk: table -> pre-training -> epochs (with evaluation) -> eval.json.

`run_training(config, out_dir)` is what `hapticjax train` calls. It trains `config.seeds` seeds at once
(vmapped; seed i uses PRNGKey(config.seed + i)), evaluates after every epoch, keeps the best epoch's
parameters per seed (highest deterministic reward, the paper reports its best epochs), and writes

  config.json      the run's Config
  table.json       the digest of the table it trains on (table.table_digest): a resume on another table
                   (a mesh set's table from the other engine, a rebuilt one) is refused
  pretrain.json    held-out pre-training accuracy per sequence length
  metrics.jsonl    one line per epoch: training-batch statistics (the stochastic policy as it trains),
                   deterministic and stochastic evaluation, losses, timing
  checkpoints/     orbax, every `checkpoint_every` epochs and at the end
  eval.json        the best epoch's deterministic and stochastic evaluation (means over seeds, and per seed)
                   and `final_epoch`, the same for the last epoch's parameters; `table.digest`, the
                   table it trained on (table.table_digest, as `hapticjax build-table` prints it)
  tb/              TensorBoard events, when tensorboardX is importable

`open_run(out_dir)` and `final_params(run, table)` read a run back: its config, the epoch of its latest
checkpoint, eval.json when it finished, and one seed's parameters of that checkpoint.

`pretrain_cache=DIR` keeps the pre-trained parameters in DIR, keyed by everything pre-training depends on
(model and pre-training options, seeds, the table's contents, jax version and backend), so runs that
differ only in RL options (Table III's five modes of one model) pre-train once; a cached result is the
very same parameters, so it changes no result.

Epoch e of a seed draws its randomness from fold_in(key, e) alone and the checkpoint holds the whole
state, so `resume=True` ends with exactly the metrics of an uninterrupted run (on the same machine).

Multi-process (parallel.initialize_distributed; `hapticjax train` under HAPTICJAX_COORDINATOR etc.):
every process calls `run_training` with the same config. The keys are the same everywhere and the
sharded programs (epochs, evaluations) split the episode batch over all processes' devices; their
outputs are replicated, so every process sees the same metrics and takes the same decisions. Host-side
state (the table, pre-trained or restored parameters) is process 0's (`from_primary`), and only process
0 writes: the run directory (checked there, so only it needs to see --out), checkpoints, the
pre-training cache. Every process returns the report.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import flax.serialization
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from hapticjax import checkpoint as ckpt
from hapticjax import parallel
from hapticjax.config import Config, ConfigError, changed_default_hint
from hapticjax.evaluate import make_evaluate, to_report
from hapticjax.table import load_or_build_table, package_versions, table_digest
from hapticjax.pretrain import run_host_loop
from hapticjax.train import TrainState, b_at, epoch_key, make_train, split_run_key, vmap_seeds


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or infinite; the run stopped and its last good checkpoint was kept."""


class RunDirError(RuntimeError):
    """The output directory does not fit the request (a run exists and resume is off, or nothing to resume)."""


@flax.struct.dataclass
class RunState:
    train: TrainState          # batched over seeds
    best_params: object        # batched over seeds
    best_reward: jax.Array     # [S] deterministic reward of the best epoch so far
    best_epoch: jax.Array      # [S] int32, 0 = after pre-training only
    epoch: jax.Array           # int32, epochs done


FINAL_EVAL_INDEX = 1_000_000   # eval key index of the final evaluation (epochs use their own index)


def _scalars(tree) -> dict:
    return {k: float(np.mean(np.asarray(v))) for k, v in tree.items() if np.ndim(v) <= 1}


def _check_out_dir(config: Config, out: Path, resume: bool) -> None:
    saved = out / "config.json"
    if resume:
        if not saved.exists():
            raise RunDirError(f"nothing to resume in {out}: no config.json")
        try:
            old = Config.load(saved)
        except ConfigError as e:
            raise RunDirError(f"cannot resume {out}: {e}") from None
        if old != config:
            a, b = old.to_dict(), config.to_dict()
            diff = sorted(f"{p}.{k}" if isinstance(a[p], dict) else p for p in a
                          for k in (a[p] if isinstance(a[p], dict) else [None])
                          if (a[p].get(k) if k else a[p]) != (b[p].get(k) if k else b[p]))
            raise RunDirError(f"cannot resume {out}: the options differ from its config.json ({', '.join(diff)})"
                              + changed_default_hint(a, b))
    elif saved.exists() or (out / "metrics.jsonl").exists():
        raise RunDirError(f"{out} already holds a run; pass --resume to continue it or choose another --out")


TABLE_FILE = "table.json"


def recorded_table_digest(out: Path) -> str | None:
    """The digest of the table a run trained on: table.json's, else eval.json's (runs from before
    table.json), else None (older runs)."""
    for name, get in ((TABLE_FILE, lambda d: d.get("digest")), ("eval.json", lambda d: d.get("table", {}).get("digest"))):
        try:
            digest = get(json.loads((out / name).read_text()))
        except (OSError, ValueError, AttributeError):
            continue
        if digest:
            return digest
    return None


def _check_table(config: Config, out: Path, digest: str) -> None:
    recorded = recorded_table_digest(out)
    if recorded is not None and recorded != digest:
        raise RunDirError(
            f"cannot resume {out}: it trained on the table with digest {recorded}, the table of --objects "
            f"{config.env.objects} --grid {config.env.grid} here has digest {digest} (rebuilt, or a mesh set's "
            f"table from the other engine: `hapticjax build-table` prints a table's digest, --backend picks "
            f"the engine); resume where that table is, or train into another --out")


def _check_everywhere(check: Callable[[], None], out: Path) -> None:
    """`check()` (raising RunDirError) on process 0, its verdict on every process (so none starts alone)."""
    error = None
    if parallel.is_primary():
        try:
            check()
        except RunDirError as e:
            error = e
    if jax.process_count() > 1 and int(parallel.from_primary(np.int32(error is not None))) and error is None:
        error = RunDirError(f"process 0 rejected the run directory {out} (its message says why)")
    if error is not None:
        raise error


def _tensorboard(out: Path):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(out / "tb"))


def seed_keys(config: Config):
    """Per seed (init + pre-training, training, evaluation) keys [S]: seed i from PRNGKey(config.seed + i)."""
    seeds = jnp.arange(config.seeds) + config.seed
    keys = jax.vmap(jax.random.PRNGKey)(seeds)
    return jax.vmap(split_run_key)(keys)


def _epoch_line(epoch: int, m, ev, seconds: float) -> dict:
    det, sto = ev["deterministic"], ev["stochastic"]
    episodes = float(np.sum(m["episodes"]))   # all seeds; in stream mode the policy sets the count
    line = dict(epoch=epoch, seconds=round(seconds, 4), episodes_per_s=round(episodes / max(seconds, 1e-9), 1),
                train={k: v for k, v in _scalars(m).items() if k != "loss_finite"},
                deterministic={k: float(np.mean(det[k])) for k in ("accuracy", "avg_glances", "avg_reward")},
                stochastic={k: float(np.mean(sto[k])) for k in ("accuracy", "avg_glances", "avg_reward")})
    if np.size(det["accuracy"]) > 1:
        line["per_seed"] = dict(accuracy=np.asarray(det["accuracy"]).tolist(),
                                avg_glances=np.asarray(det["avg_glances"]).tolist(),
                                avg_reward=np.asarray(det["avg_reward"]).tolist())
    return line


def _report(ev, object_names, best_epoch) -> dict:
    """eval.json: the top level is the deterministic evaluation averaged over seeds."""
    seeds = []
    for s in range(np.size(best_epoch)):
        one = to_report(jax.tree.map(lambda x: np.asarray(x)[s], ev), object_names)
        seeds.append(dict(one["deterministic"], stochastic=one["stochastic"], best_epoch=int(np.asarray(best_epoch)[s])))
    mean = lambda key, mode=None: float(np.mean([(s[mode] if mode else s)[key] for s in seeds]))
    per_object = {n: dict(accuracy=float(np.mean([s["per_object"][n]["accuracy"] for s in seeds])),
                          glances=float(np.mean([s["per_object"][n]["glances"] for s in seeds])))
                  for n in object_names}
    out = dict(accuracy=mean("accuracy"), avg_glances=mean("avg_glances"), avg_reward=mean("avg_reward"),
               per_object=per_object,
               stochastic={k: mean(k, "stochastic") for k in ("accuracy", "avg_glances", "avg_reward")},
               seeds=seeds)
    # Many episodes per object (noise on, evaluate.py): the standard error of the mean over seeds.
    se = lambda key, mode=None: float(np.sqrt(np.sum([(s[mode] if mode else s)[key] ** 2 for s in seeds])) / len(seeds))
    if "accuracy_se" in seeds[0]:
        out.update(accuracy_se=se("accuracy_se"), avg_glances_se=se("avg_glances_se"))
    if "accuracy_se" in seeds[0]["stochastic"]:
        out["stochastic"].update(accuracy_se=se("accuracy_se", "stochastic"),
                                 avg_glances_se=se("avg_glances_se", "stochastic"))
    return out


def pretrain_key(config: Config, table) -> str:
    """Digest of what pre-training depends on: the model and pre-training options, the seeds, the table's
    arrays, the source of the code that pre-trains (pretrain.py, networks.py), the library versions and
    the backend (float results may differ across them)."""
    from hapticjax import networks, pretrain  # noqa: PLC0415

    desc = dict(model=config.to_dict()["model"], pretrain=config.to_dict()["pretrain"], seed=config.seed,
                seeds=config.seeds, versions=package_versions(("jax", "jaxlib", "flax", "optax", "numpy")),
                backend=jax.default_backend(),
                x64=bool(jax.config.jax_enable_x64))
    h = hashlib.sha256(json.dumps(desc, sort_keys=True).encode())
    for module in (pretrain, networks):
        h.update(Path(module.__file__).read_bytes())
    # the footprint is derived from the pressure: left out, so the keys of tables before it stay
    _hash_arrays(h, table.replace(footprint=None) if hasattr(table, "footprint") else table)
    return h.hexdigest()[:20]


def _hash_arrays(h, tree):
    """Feed every leaf of `tree` into the hash `h`: its dtype, shape and bytes (so equal arrays hash
    equal and a reshaped or recast one does not)."""
    for leaf in jax.tree.leaves(tree):
        a = np.asarray(leaf)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h


def pretrain_cached(trainer, k_pre, params, table, config: Config, cache: str | Path | None, progress: bool,
                    store: bool = True):
    """(pre-trained params, pre-training metrics), from `cache` when it holds this pre-training (a
    directory of files named by `pretrain_key`; None: no cache), else pre-trained and, if `store`,
    stored there."""
    path = None if cache is None else Path(cache) / f"pretrain-{pretrain_key(config, table)}.msgpack"
    if path is not None and path.exists():
        try:
            blob = flax.serialization.msgpack_restore(path.read_bytes())
            restored = flax.serialization.from_state_dict(params, blob["params"])
            if jax.tree.structure(restored) == jax.tree.structure(params) and all(
                    np.shape(a) == np.shape(b) for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(params))):
                return jax.tree.map(jnp.asarray, restored), blob["metrics"]
        except Exception:  # noqa: BLE001 - a truncated or foreign file: pre-train and overwrite it
            pass
    params, pre = run_host_loop(trainer.pretrainer, k_pre, params, table, batched=True, progress=progress)
    if path is not None and store:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_bytes(flax.serialization.msgpack_serialize(
            dict(params=flax.serialization.to_state_dict(jax.device_get(params)), metrics=jax.device_get(pre))))
        tmp.replace(path)   # atomic: a concurrent or killed run never leaves half a file
    return params, pre


_PROGRAMS: dict = {}      # (make_train, make_evaluate, config, table digest, multi) -> programs
PROGRAMS_KEPT = 4


def _table_digest(table) -> str:
    """The table's structure (static fields included) and arrays, hashed: equal tables, equal digests."""
    return _hash_arrays(hashlib.sha256(repr(jax.tree.structure(table)).encode()), table).hexdigest()


def _programs(config: Config, table, multi: bool):
    """(trainer, fresh_params, epoch, evaluate, final evaluate) of `config` on `table`, jitted once per
    process for each (config, table contents): a resume, a rerun or another run of the same config (the
    tests) traces and loads nothing again. Left out of the key, as only the host reads them: the seed
    and the checkpoint interval (seed_keys, the epoch loop), b and the b curriculum (b is an argument
    of every program; b_at runs on the host). The last PROGRAMS_KEPT entries are kept. Multi-process
    runs build theirs afresh each time (kept out until verified there)."""
    config = dataclasses.replace(config, seed=0, checkpoint_every=1)
    host_only = dataclasses.replace(config, env=dataclasses.replace(config.env, b=0.5),
                                    train=dataclasses.replace(config.train, b_start=0.0, b_ramp=1.0))
    key = (make_train, make_evaluate, host_only, _table_digest(table), multi)
    if not multi and key in _PROGRAMS:
        return _PROGRAMS[key]
    trainer = make_train(config, table)
    # Seeds vmapped; the table is an argument of the compiled functions, not a constant in them.
    # Multi-process: outputs replicated on every device, so each process reads them whole.
    jit = functools.partial(jax.jit, out_shardings=parallel.replicated()) if multi else jax.jit
    evaluate = lambda episodes=None: make_evaluate(config, table, trainer.model, episodes)
    eval_jit = jit(vmap_seeds(evaluate(), (0, 0, None, None)))
    # the final evaluation is the per-epoch one when it runs as many episodes (one program, traced once)
    final_jit = (eval_jit if config.train.final_eval_episodes == config.train.eval_episodes
                 else jit(vmap_seeds(evaluate(config.train.final_eval_episodes), (0, 0, None, None))))
    programs = (trainer, jax.jit(jax.vmap(trainer.fresh_params_fn, in_axes=(0, None))),
                jit(vmap_seeds(trainer.epoch_fn, (0, 0, None, None))), eval_jit, final_jit)
    if multi:
        return programs
    while len(_PROGRAMS) >= PROGRAMS_KEPT:
        _PROGRAMS.pop(next(iter(_PROGRAMS)))
    _PROGRAMS[key] = programs
    return programs


def _keys_at(keys, epoch):
    """Every seed's key of `epoch` (train.epoch_key) from its stream `keys` [S]."""
    return jax.vmap(epoch_key, (0, None))(keys, epoch)


def compile_epoch_programs(config: Config, table) -> None:
    """Compile the epoch and both evaluations of `run_training(config)` on `table`, lowered from the
    shapes their arguments will have, nothing run. run_training calls it in a thread while pre-training
    runs: on a CPU pre-training leaves part of a core idle, and the epoch program alone compiles for
    ~20 s on the 2-core machine (docs/performance.md, "A fresh make train"). For one process and a run
    on one device (parallel.spreads false); otherwise it does nothing (the programs compile when first
    called, as they always did)."""
    if jax.process_count() > 1 or parallel.spreads(config.train.batch_size):
        return
    trainer, fresh_jit, epoch_jit, eval_jit, final_jit = _programs(config, table, False)
    k_init, k_train, k_eval = seed_keys(config)
    b = jnp.float32(config.env.b)
    params, _ = jax.eval_shape(fresh_jit, k_init, table)
    train_state = jax.eval_shape(lambda p: TrainState(params=p, opt_state=jax.vmap(trainer.tx.init)(p)), params)
    epoch_jit.lower(train_state, _keys_at(k_train, 0), b_at(config.train, b, 0), table).compile()
    eval_jit.lower(params, _keys_at(k_eval, 0), b, table).compile()
    if final_jit is not eval_jit:
        final_jit.lower(params, _keys_at(k_eval, FINAL_EVAL_INDEX), b, table).compile()


def _compiling_meanwhile(config: Config, table):
    """A started thread running compile_epoch_programs; a failure only warns (the programs then compile
    when first called)."""
    def work():
        try:
            compile_epoch_programs(config, table)
        except Exception as e:  # noqa: BLE001 - an optimisation: the run compiles as usual
            print(f"hapticjax: compiling the epoch programs during pre-training failed ({type(e).__name__}: "
                  f"{e}); they compile when first run", file=sys.stderr)
    thread = threading.Thread(target=work, name="hapticjax-compile", daemon=True)
    thread.start()
    return thread


def run_training(config: Config, out_dir: str | Path, *, resume: bool = False, progress: bool = True,
                 table=None, on_epoch: Callable[[dict], None] | None = None,
                 pretrain_cache: str | Path | None = None) -> dict:
    """Train, evaluate and write the run directory (see module doc); returns the eval.json content.
    `table` skips loading (it must be the table of config.env); `on_epoch(line)` is called after each
    epoch's metrics line (and checkpoint) is written; `pretrain_cache` see the module doc. Raises RunDirError for an unusable out_dir and
    NonFiniteLossError if the loss diverges (the last good checkpoint stays)."""
    out = Path(out_dir)
    _check_everywhere(lambda: _check_out_dir(config, out, resume), out)
    primary, multi = parallel.is_primary(), jax.process_count() > 1
    progress = progress and primary
    if table is None:
        table = load_or_build_table(config.env.objects, config.env.grid, progress=progress)
    if multi:
        table = jax.tree.map(jnp.asarray, parallel.from_primary(table))
    digest = table_digest(jax.device_get(table.pressure), jax.device_get(table.pose))
    # a resumed run's table is the one it trained on, checked before anything compiles (every process
    # joins the verdict, whatever its own `resume`: process 0's decides, as for restoring)
    _check_everywhere(lambda: resume and _check_table(config, out, digest), out)
    if primary and resume and not (out / TABLE_FILE).exists():   # a run started before table.json
        (out / TABLE_FILE).write_text(json.dumps({"digest": digest, "recorded": "at a resume"}) + "\n")
    trainer, fresh_jit, epoch_jit, eval_jit, final_jit = _programs(config, table, multi)
    k_init, k_train, k_eval = seed_keys(config)
    b = jnp.float32(config.env.b)
    final_v = lambda params, keys, b: final_jit(params, keys, b, table)
    epoch_v = lambda state, keys, b: epoch_jit(state, keys, b, table)
    eval_v = lambda params, keys, b: eval_jit(params, keys, b, table)

    mngr = None
    if primary:
        out.mkdir(parents=True, exist_ok=True)
        mngr = ckpt.manager(out)
    # init_fn's two halves, pre-training as a host loop of jitted steps (pretrain.Pretrainer: ~6x faster
    # than its scan on XLA:CPU, the same updates).
    params, k_pre = fresh_jit(k_init, table)
    restoring = primary and resume and ckpt.latest_step(mngr) is not None
    if multi:
        restoring = bool(parallel.from_primary(np.int32(restoring)))
    if restoring:
        pre = None                                 # restored below; pre-training is not repeated
    else:
        # Every process pre-trains (process-local programs, no collectives), then takes process 0's result.
        # Meanwhile the epoch programs compile in a thread (compile_epoch_programs).
        compiling = _compiling_meanwhile(config, table) if not multi else None
        try:
            params, pre = pretrain_cached(trainer, k_pre, params, table, config, pretrain_cache, progress,
                                          store=primary)
        finally:
            if compiling is not None:
                compiling.join()
        if multi:
            params = jax.tree.map(jnp.asarray, parallel.from_primary(params))
    state = TrainState(params=params, opt_state=jax.vmap(trainer.tx.init)(params))
    fresh = RunState(train=state, best_params=state.params, best_reward=jnp.full((config.seeds,), -jnp.inf),
                     best_epoch=jnp.zeros((config.seeds,), jnp.int32), epoch=jnp.zeros((), jnp.int32))
    metrics_path = out / "metrics.jsonl"
    # On several devices the state is replicated from the start, as every epoch's outputs are: else the
    # first epoch's and evaluation's inputs (single-device arrays) and the second's differ in sharding and
    # each program compiles twice (measured: epoch 2 of a 2-device CPU run took 21.7 s, epoch 3 0.14 s).
    # A batch that does not split over the devices stays on the first (parallel.spreads).
    spread = parallel.spreads(config.train.batch_size)
    place = (lambda t: jax.device_put(t, parallel.replicated())) if spread else (lambda t: t)
    if restoring:
        run, start = fresh, 0
        if primary:
            run, start = ckpt.restore(mngr, fresh)
            lines = metrics_path.read_text().splitlines() if metrics_path.exists() else []
            metrics_path.write_text("".join(l + "\n" for l in lines if json.loads(l)["epoch"] <= start))
        if multi:
            run, start = jax.tree.map(jnp.asarray, parallel.from_primary((run, np.int32(start))))
            start = int(start)
        run = place(run)
    else:
        # No checkpoint yet: start over (also for --resume of a run killed before its first checkpoint).
        run, start = place(fresh), 0
        if primary:
            config.save(out / "config.json")
            (out / TABLE_FILE).write_text(json.dumps({"digest": digest}) + "\n")
            (out / "pretrain.json").write_text(json.dumps(dict(
                loss=np.asarray(pre["loss"]).tolist(),
                accuracy_per_length={str(config.pretrain.min_len + i): v for i, v in enumerate(
                    np.asarray(pre["accuracy_per_length"]).mean(0).tolist())}), indent=2) + "\n")
            metrics_path.write_text("")
        ev0 = eval_v(run.train.params, _keys_at(k_eval, 0), b)
        # From the host, like each epoch's reward below: the evaluation's outputs span every device
        # when its batch splits, and the best parameters picked with a reward placed so took that
        # sharding, so the final evaluation compiled twice (the best and the last parameters).
        run = run.replace(best_reward=jnp.asarray(jax.device_get(ev0["deterministic"]["avg_reward"])))

    writer = _tensorboard(out) if primary else None
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=config.train.epochs, initial=start, desc="train", unit="epoch")
    try:
        for e in range(start, config.train.epochs):
            t0 = time.perf_counter()
            state, m = epoch_v(run.train, _keys_at(k_train, e), b_at(config.train, b, e))
            ev = eval_v(state.params, _keys_at(k_eval, e + 1), b)
            m, ev = jax.device_get((m, ev))
            seconds = time.perf_counter() - t0
            if not np.all(m["loss_finite"]):
                bad = [int(config.seed + s) for s in np.flatnonzero(~np.asarray(m["loss_finite"], bool))]
                last = ckpt.latest_step(mngr) if mngr is not None else None
                raise NonFiniteLossError(
                    f"non-finite loss in epoch {e + 1} (seed {', '.join(map(str, bad))}); stopped. "
                    f"Last good checkpoint: {'none' if last is None else f'epoch {last}'} in {ckpt.checkpoint_dir(out)}")
            reward = jnp.asarray(ev["deterministic"]["avg_reward"])
            better = reward > run.best_reward
            pick = lambda new, old: jnp.where(better.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)
            run = RunState(train=state, best_params=jax.tree.map(pick, state.params, run.best_params),
                           best_reward=jnp.where(better, reward, run.best_reward),
                           best_epoch=jnp.where(better, e + 1, run.best_epoch), epoch=jnp.asarray(e + 1, jnp.int32))
            line = _epoch_line(e + 1, m, ev, seconds)
            if primary:
                with metrics_path.open("a") as f:
                    f.write(json.dumps(line) + "\n")
            if writer is not None:
                for group in ("train", "deterministic", "stochastic"):
                    for k, v in line[group].items():
                        writer.add_scalar(f"{group}/{k}", v, e + 1)
                writer.add_scalar("episodes_per_s", line["episodes_per_s"], e + 1)
            if bar is not None:
                d = line["deterministic"]
                bar.set_postfix(acc=f"{d['accuracy']:.3f}", glances=f"{d['avg_glances']:.2f}",
                                train_glances=f"{line['train']['glances']:.2f}", eps=f"{line['episodes_per_s']:.0f}")
                bar.update(1)
            if mngr is not None and ((e + 1) % config.checkpoint_every == 0 or e + 1 == config.train.epochs):
                ckpt.save(mngr, e + 1, run)
            if on_epoch is not None:
                on_epoch(line)
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.close()
        if mngr is not None:
            mngr.wait_until_finished()

    final = final_v(run.best_params, _keys_at(k_eval, FINAL_EVAL_INDEX), b)
    report = _report(jax.device_get(final), table.object_names, run.best_epoch)
    last = _report(jax.device_get(final_v(run.train.params, _keys_at(k_eval, FINAL_EVAL_INDEX), b)),
                   table.object_names, jnp.full((config.seeds,), config.train.epochs))
    # The last epoch's parameters too, per seed (experiments report the final epoch as mean +- sd).
    report["final_epoch"] = {k: last[k] for k in ("accuracy", "avg_glances", "avg_reward", "per_object",
                                                   "stochastic", "seeds", "accuracy_se", "avg_glances_se")
                             if k in last}
    # which table it trained on (a mesh set's CPU and GPU tables come from two engines: table.py)
    report["table"] = {"digest": digest}
    if primary:
        (out / "eval.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def format_results(report: dict) -> str:
    """The result table of one run (Table III layout), from eval.json's content."""
    rows = [("deterministic (best epoch)", report),
            ("stochastic (best epoch)", report["stochastic"]),
            ("deterministic (last epoch)", report.get("final_epoch"))]
    lines = [f"{'policy':<28}{'accuracy':>10}{'avg N':>8}{'avg reward':>12}"]
    for name, r in rows:
        if r:
            se = f"  (+- {100 * r['accuracy_se']:.2f}% / {r['avg_glances_se']:.2f} s.e.)" if "accuracy_se" in r else ""
            lines.append(f"{name:<28}{100 * r['accuracy']:>9.2f}%{r['avg_glances']:>8.2f}{r['avg_reward']:>12.3f}{se}")
    seeds = report.get("seeds", [])
    if len(seeds) > 1:
        lines.append("per seed: " + ", ".join(f"{100 * s['accuracy']:.1f}%/{s['avg_glances']:.2f}" for s in seeds))
    names = list(report["per_object"])
    lines.append("glances per object: " + " ".join(f"{report['per_object'][n]['glances']:.2f}" for n in names))
    wrong = [n for n in names if report["per_object"][n]["accuracy"] < 1.0]
    if wrong:
        lines.append("misclassified: " + ", ".join(wrong))
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class SavedRun:
    """A run directory as written by run_training: its config, the epochs done by its latest checkpoint,
    and its eval.json (None until the run finished)."""

    path: Path
    config: Config
    epoch: int
    eval: dict | None


def open_run(out_dir: str | Path) -> SavedRun:
    """The run in `out_dir`; raises RunDirError (one line) where there is none, its config.json does not
    parse, or it holds no checkpoint yet."""
    out = Path(out_dir)
    if not out.is_dir():
        raise RunDirError(f"{out}: no such run directory")
    if not (out / "config.json").exists():
        raise RunDirError(f"{out}: no config.json (not a run directory)")
    try:
        config = Config.load(out / "config.json")
    except ConfigError as e:
        raise RunDirError(f"{out / 'config.json'}: {e}") from None
    steps = [int(p.name) for p in ckpt.checkpoint_dir(out).glob("*") if p.is_dir() and p.name.isdigit()]
    if not steps:
        raise RunDirError(f"{out}: no checkpoint yet (a run writes its first after {config.checkpoint_every} epochs)")
    report = None
    if (out / "eval.json").exists():
        try:
            report = json.loads((out / "eval.json").read_text())
        except json.JSONDecodeError:
            raise RunDirError(f"{out / 'eval.json'}: not valid JSON") from None
    return SavedRun(path=out.absolute(), config=config, epoch=max(steps), eval=report)


def restore_run_state(run: SavedRun, table, *, directory: str | Path | None = None) -> RunState:
    """The RunState of every seed at `run.epoch`, read without writing anything into the run. `table`
    is the run's table (it fixes the parameter shapes). `directory` holds the orbax checkpoints (default
    the run's checkpoints/; the experiments keep copies of some in another, experiments/snapshots.py).
    Raises RunDirError if the checkpoint does not match this hapticjax's training state; warns (stderr)
    when `table` is not the one the run trained on (its recorded digest)."""
    config = run.config
    recorded = recorded_table_digest(run.path)
    if recorded is not None and recorded != (here := table_digest(jax.device_get(table.pressure),
                                                                   jax.device_get(table.pose))):
        print(f"hapticjax: warning: {run.path} trained on the table with digest {recorded}; this table has "
              f"digest {here} (rebuilt, or from the other engine): what follows is on this one", file=sys.stderr)
    trainer = make_train(config, table)
    shapes = jax.eval_shape(jax.vmap(trainer.fresh_params_fn, in_axes=(0, None)), seed_keys(config)[0], table)[0]
    zeros = lambda tree: jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), tree)
    params = zeros(shapes)
    state = TrainState(params=params, opt_state=zeros(jax.eval_shape(jax.vmap(trainer.tx.init), params)))
    template = RunState(train=state, best_params=params, best_reward=jnp.zeros((config.seeds,), jnp.float32),
                        best_epoch=jnp.zeros((config.seeds,), jnp.int32), epoch=jnp.zeros((), jnp.int32))
    where = "" if directory is None else f" in {directory}"
    mngr = ckpt.reader(ckpt.checkpoint_dir(run.path) if directory is None else directory)
    try:
        restored, _ = ckpt.restore(mngr, template, step=run.epoch)
    except (ValueError, KeyError, FileNotFoundError) as e:   # another structure: written by another version
        raise RunDirError(f"{run.path}: checkpoint {run.epoch}{where} does not match this hapticjax's training "
                          f"state ({str(e).splitlines()[0][:120] if str(e) else type(e).__name__})") from None
    finally:
        mngr.close()
    return restored


def final_params(run: SavedRun, table, seed_index: int = 0):
    """The training parameters (not the best epoch's) of seed `seed_index` at `run.epoch`, the run's
    final ones once it finished (restore_run_state)."""
    if not 0 <= seed_index < run.config.seeds:
        raise RunDirError(f"{run.path}: seed index {seed_index} out of range (the run has {run.config.seeds} seeds)")
    return jax.tree.map(lambda x: x[seed_index], restore_run_state(run, table).train.params)
