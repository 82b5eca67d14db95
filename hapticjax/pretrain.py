"""Classifier pre-training on random glance sequences (paper Sec. III-D, IV-E).

The policy can only learn informative glances from the reward of a classifier that already works, so
the embedding, g0, the sequence model and the classification head are first trained with cross-entropy
on sequences of uniformly random glance positions, labelled at their end: `sequences_per_object` per
object (10,000 by default) with lengths min_len..max_len.

Lengths are stratified rather than drawn independently: each (object, length) pair gets an equal share
(rounded up), and every update takes the same number of sequences of each length, one static shape per
length. That is the same distribution as uniform lengths, but no glance is computed for padding (a
padded batch of lengths 1..8 wastes 44% of the embedding work, the dominant cost on CPU). The data
(positions) are drawn once per run, so `epochs` > 1 repeats the same set in a fresh order each pass;
observations come from the table inside the jitted step, never materialised.

With the env's noise on (`EnvConfig.noisy`: the mesh sets' observation noise and random shift, or
pose noise and an object offset), each sequence is observed as the env observes an episode: one
`env.reset` per sequence (its cell shift and offset, as the authors shift each pre-training sequence)
and each glance through `env.glance_observation` (its observation noise), with fresh noise in every
update; the held-out accuracy is measured the same way. Without noise the glances are plain table
lookups, as before.

The policy and value heads get no gradient here (their loss is not part of this objective).
Reported: the final training loss and held-out accuracy per sequence length.
"""

from __future__ import annotations

import functools

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from hapticjax import env as env_lib
from hapticjax.config import Config
from hapticjax.networks import HapticModel
from hapticjax.table import GlanceTable, lookup


def random_sequences(key: jax.Array, num_objects: int, count: int, length: int, action_dim: int):
    """`count` sequences per object of one length: (objects [N], positions [N, length, d] uniform in
    [-1, 1]), N = K * count, objects in blocks."""
    objects = jnp.repeat(jnp.arange(num_objects, dtype=jnp.int32), count)
    positions = jax.random.uniform(key, (objects.shape[0], length, action_dim), minval=-1.0, maxval=1.0)
    return objects, positions


def observe(table: GlanceTable, objects: jax.Array, positions: jax.Array):
    """Table entries for a batch of glance sequences: pressure [B, T, 16, 16], pose [B, T, 7]."""
    per_glance = jax.vmap(lookup, (None, None, 0))
    return jax.vmap(per_glance, (None, 0, 0))(table, objects, positions)


def observe_noisy(key: jax.Array, table: GlanceTable, objects: jax.Array, positions: jax.Array,
                  env_params: env_lib.EnvParams):
    """What the env observes for a batch of glance sequences (module docstring): one reset per
    sequence (its shift and offset), the observation noise of each glance. pressure [B, T, 16, 16],
    pose [B, T, 7]."""
    def one(k, obj, glances):
        _, state = env_lib.reset(k, env_params, table, object_index=obj)
        keys = jax.random.split(jax.random.fold_in(k, 2), glances.shape[0])
        obs = jax.vmap(lambda kg, g: env_lib.glance_observation(kg, state, g, env_params, table))(keys, glances)
        return obs.pressure, obs.pose
    return jax.vmap(one)(jax.random.split(key, objects.shape[0]), objects, positions)


def classify_logits(model: HapticModel, params, table: GlanceTable, objects, positions, lengths,
                    noise: tuple[jax.Array, env_lib.EnvParams] | None = None):
    """Class logits after each sequence; `noise` = (key, env params) observes as the env does."""
    pressure, pose = observe(table, objects, positions) if noise is None else observe_noisy(
        noise[0], table, objects, positions, noise[1])
    g = model.apply({"params": params}, pressure, pose, method=HapticModel.embed)
    lengths = jnp.broadcast_to(jnp.asarray(lengths, jnp.int32), objects.shape)
    h = model.apply({"params": params}, g, lengths, method=HapticModel.encode)
    return model.apply({"params": params}, h, method=HapticModel.heads).cls_logits


class Pretrainer(NamedTuple):
    """`pretrain(key, params, table) -> (params, metrics)`: the whole pre-training as one `lax.scan`.
    `prepare`, `step`, `finish`: the same computation in pieces, for a host loop over `num_steps`
    jitted steps (`run_host_loop`). On XLA:CPU the scan version runs ~6x slower than the same steps
    called one by one (measured with jax 0.10.2 on the 2-core machine: 600 vs 100 ms per update; a
    while-loop body of big convolutions runs slowly on the CPU thunk runtime), so `hapticjax train`
    uses the host loop; the scan stays for `train_fn` (one compiled run, vmapped over b in sweeps)."""

    pretrain: Callable
    prepare: Callable
    step: Callable
    finish: Callable
    num_steps: int


def run_host_loop(pre: Pretrainer, key, params, table, *, batched: bool = False, progress: bool = False):
    """`pre.pretrain` as a Python loop of jitted steps (same updates, same order). `batched`: key and
    params carry a leading seed axis (every piece vmapped). `progress`: a tqdm bar over the updates."""
    prepare, step, finish = _jitted_pieces(pre, batched)
    state, index = prepare(key, params, table)
    steps_per_pass = index.shape[2 if batched else 1]
    flat = index.reshape(index.shape[:1] + (-1,) + index.shape[3:]) if batched else index.reshape((-1,) + index.shape[2:])
    losses = []
    bar = None
    if progress:
        from tqdm.auto import tqdm  # noqa: PLC0415
        bar = tqdm(total=pre.num_steps, desc="pre-train", unit="update")
    for i in range(pre.num_steps):
        state, loss = step(state, flat[:, i] if batched else flat[i], table)
        losses.append(loss)
        if bar is not None and (i % 20 == 19 or i + 1 == pre.num_steps):
            bar.update(i + 1 - bar.n)
    if bar is not None:
        bar.close()
    tail = jnp.stack(losses[-steps_per_pass:], axis=-1) if losses else jnp.zeros(flat.shape[:1] + (0,) if batched else (0,))
    return finish(state, tail, table)


@functools.lru_cache(maxsize=8)
def _jitted_pieces(pre: Pretrainer, batched: bool):
    """`pre`'s prepare, step and finish, jitted (and vmapped over seeds if `batched`) once per Pretrainer:
    a second host loop over the same Pretrainer (run.py reuses it for a resume or a rerun of one config
    in a process) traces nothing again."""
    v = (lambda f, axes: jax.vmap(f, in_axes=axes)) if batched else (lambda f, axes: f)
    return (jax.jit(v(pre.prepare, (0, 0, None))), jax.jit(v(pre.step, (0, 0, None)), donate_argnums=0),
            jax.jit(v(pre.finish, (0, 0, None))))


def make_pretrain(config: Config, table: GlanceTable, model: HapticModel, eval_per_length: int = 40) -> Pretrainer:
    """The pre-training of `config` (see Pretrainer; the table is an argument, so it is not compiled in
    as a constant; `table` here only fixes shapes); metrics["accuracy_per_length"][i] is the held-out
    accuracy (fresh sequences, `eval_per_length` per object) for length min_len + i."""
    pc = config.pretrain
    k, d = table.num_objects, table.lo.shape[0]
    lengths = tuple(range(pc.min_len, pc.max_len + 1))
    per_cell = -(-pc.sequences_per_object // len(lengths))      # per (object, length)
    n = k * per_cell                                            # sequences per length
    per_step = max(1, pc.batch_size // len(lengths))            # per length and update
    steps_per_epoch = -(-n // per_step)
    tx = optax.adam(pc.lr)
    noisy = config.env.noisy
    env_params = env_lib.make_params(config.env)

    def observe_batches(batches, table, key):
        """pressure [G, 16, 16], pose [G, 7] of every glance of the batches, flattened in order."""
        if not noisy:
            flat = jnp.concatenate([p.reshape(-1, d) for _, p in batches])
            flat_obj = jnp.concatenate([jnp.repeat(o, p.shape[1]) for o, p in batches])
            return jax.vmap(lookup, (None, 0, 0))(table, flat_obj, flat)
        obs = [observe_noisy(kb, table, o, p, env_params)
               for (o, p), kb in zip(batches, jax.random.split(key, len(batches)))]
        return (jnp.concatenate([pr.reshape((-1,) + pr.shape[2:]) for pr, _ in obs]),
                jnp.concatenate([po.reshape(-1, po.shape[-1]) for _, po in obs]))

    # One seed: lax's convolution is faster on its big batch (on the 2-core CPU 59 against 102 ms per
    # update); several seeds vmapped: the shifted one (405 against 757 ms for 5). docs/performance.md.
    embedder = model.clone(shifted_conv=False) if config.seeds == 1 else model

    def loss_fn(params, batches, table, key):
        # One embedding call for the glances of every length (big convolutions are cheaper on CPU).
        pressure, pose = observe_batches(batches, table, key)
        g_all = embedder.apply({"params": params}, pressure, pose, method=HapticModel.embed)
        total, start = 0.0, 0
        for (o, p) in batches:
            size = p.shape[0] * p.shape[1]
            g = g_all[start:start + size].reshape(p.shape[0], p.shape[1], -1)
            start += size
            h = model.apply({"params": params}, g, jnp.full(o.shape, p.shape[1]), method=HapticModel.encode)
            logits = model.apply({"params": params}, h, method=HapticModel.heads).cls_logits
            total = total + optax.softmax_cross_entropy_with_integer_labels(logits, o).mean()
        return total / len(batches)

    def accuracy_per_length(params, key, table):
        acc = []
        for length, kl in zip(lengths, jax.random.split(key, len(lengths))):
            objects, positions = random_sequences(kl, k, eval_per_length, length, d)
            noise = (jax.random.fold_in(kl, 1), env_params) if noisy else None
            logits = classify_logits(model, params, table, objects, positions, length, noise)
            acc.append(jnp.mean(jnp.argmax(logits, -1) == objects))
        return jnp.stack(acc)

    def prepare(key, params, table):
        """(state, index) of a run: state = (params, opt_state, data, k_eval, k_obs); index[e, i] holds,
        per length, the sequences of update i of pass e; k_obs the observation noise's key (noisy envs)."""
        k_data, k_order, k_eval = jax.random.split(key, 3)
        data = [random_sequences(kd, k, per_cell, length, d)
                for length, kd in zip(lengths, jax.random.split(k_data, len(lengths)))]

        def order(ke):
            idx = []
            for kl in jax.random.split(ke, len(lengths)):
                perm = jax.random.permutation(kl, n)
                idx.append(perm[jnp.arange(steps_per_epoch * per_step) % n].reshape(steps_per_epoch, per_step))
            return jnp.stack(idx, axis=1)                      # [steps, lengths, per_step]

        index = jax.vmap(order)(jax.random.split(k_order, max(pc.epochs, 1)))
        return (params, tx.init(params), data, k_eval, jax.random.fold_in(key, 3)), index

    def step(state, idx, table):
        """One update on the sequences idx [lengths, per_step]; returns (state, loss)."""
        params, opt_state, data, k_eval, k_obs = state
        k_obs, k_step = jax.random.split(k_obs) if noisy else (k_obs, k_obs)
        batches = [(objects[i], positions[i]) for (objects, positions), i in zip(data, idx)]
        loss, grads = jax.value_and_grad(loss_fn)(params, batches, table, k_step)
        upd, opt_state = tx.update(grads, opt_state, params)
        return (optax.apply_updates(params, upd), opt_state, data, k_eval, k_obs), loss

    def finish(state, losses, table):
        """(params, metrics) from the final state and the last pass's losses [steps]."""
        params, _, _, k_eval, _ = state
        tail = max(1, steps_per_epoch // 10)
        loss = losses[-tail:].mean() if pc.epochs else jnp.float32(jnp.nan)
        return params, dict(loss=loss, accuracy_per_length=accuracy_per_length(params, k_eval, table))

    def pretrain(key, params, table):
        state, index = prepare(key, params, table)
        if pc.epochs == 0:
            return finish(state, jnp.zeros((0,)), table)
        state, losses = jax.lax.scan(lambda s, i: step(s, i, table), state, index.reshape((-1,) + index.shape[2:]))
        return finish(state, losses[-steps_per_epoch:], table)

    return Pretrainer(pretrain=pretrain, prepare=prepare, step=step, finish=finish,
                      num_steps=pc.epochs * steps_per_epoch)
