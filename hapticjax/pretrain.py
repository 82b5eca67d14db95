"""Classifier pre-training on random glance sequences (paper Sec. III-D, IV-E).

The policy can only learn informative glances from the reward of a classifier that already works, so
the embedding, g0, the sequence model and the classification head are first trained with cross-entropy
on sequences of uniformly random glance positions: `sequences_per_object` per object (10,000 by
default, balanced exactly), each of a length drawn uniformly from min_len..max_len, labelled at its end.
The data are drawn once per run (positions and lengths), so `epochs` > 1 repeats the same set in a
fresh order each pass; observations come from the table inside the jitted step, never materialised.

The policy and value heads get no gradient here (their loss is not part of this objective).
Reported: the final training loss and held-out accuracy per sequence length.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

from hapticjax.config import Config
from hapticjax.networks import HapticModel
from hapticjax.table import GlanceTable, lookup


def random_sequences(key: jax.Array, num_objects: int, per_object: int, min_len: int, max_len: int, action_dim: int):
    """(objects [N], positions [N, max_len, d] uniform in [-1, 1], lengths [N]) with N = K * per_object."""
    k_pos, k_len = jax.random.split(key)
    n = num_objects * per_object
    objects = jnp.repeat(jnp.arange(num_objects, dtype=jnp.int32), per_object)
    positions = jax.random.uniform(k_pos, (n, max_len, action_dim), minval=-1.0, maxval=1.0)
    lengths = jax.random.randint(k_len, (n,), min_len, max_len + 1)
    return objects, positions, lengths


def observe(table: GlanceTable, objects: jax.Array, positions: jax.Array):
    """Table entries for a batch of glance sequences: pressure [B, T, 16, 16], pose [B, T, 7]."""
    per_glance = jax.vmap(lookup, (None, None, 0))
    return jax.vmap(per_glance, (None, 0, 0))(table, objects, positions)


def classify_logits(model: HapticModel, params, table: GlanceTable, objects, positions, lengths):
    pressure, pose = observe(table, objects, positions)
    g = model.apply({"params": params}, pressure, pose, method=HapticModel.embed)
    h = model.apply({"params": params}, g, lengths, method=HapticModel.encode)
    return model.apply({"params": params}, h, method=HapticModel.heads).cls_logits


def make_pretrain(config: Config, table: GlanceTable, model: HapticModel, eval_per_length: int = 40):
    """Returns pure `pretrain(key, params) -> (params, metrics)`; metrics["accuracy_per_length"][i] is the
    held-out accuracy for sequences of length min_len + i."""
    pc = config.pretrain
    k, d = table.num_objects, table.lo.shape[0]
    n = k * pc.sequences_per_object
    steps_per_epoch = -(-n // pc.batch_size)
    tx = optax.adam(pc.lr)
    lengths_eval = jnp.arange(pc.min_len, pc.max_len + 1)

    def loss_fn(params, objects, positions, lengths):
        logits = classify_logits(model, params, table, objects, positions, lengths)
        return optax.softmax_cross_entropy_with_integer_labels(logits, objects).mean()

    def accuracy_per_length(params, key):
        def one(kl, length):
            objects, positions, _ = random_sequences(kl, k, eval_per_length, pc.max_len, pc.max_len, d)
            logits = classify_logits(model, params, table, objects, positions, jnp.full(objects.shape, length))
            return jnp.mean(jnp.argmax(logits, -1) == objects)
        return jax.lax.map(lambda a: one(*a), (jax.random.split(key, lengths_eval.shape[0]), lengths_eval))

    def pretrain(key, params):
        k_data, k_order, k_eval = jax.random.split(key, 3)
        if pc.epochs == 0:
            return params, dict(loss=jnp.nan, accuracy_per_length=accuracy_per_length(params, k_eval))
        objects, positions, lengths = random_sequences(k_data, k, pc.sequences_per_object, pc.min_len, pc.max_len, d)

        def step(carry, idx):
            params, opt_state = carry
            loss, grads = jax.value_and_grad(loss_fn)(params, objects[idx], positions[idx], lengths[idx])
            upd, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, upd), opt_state), loss

        def epoch(carry, ke):
            order = jax.random.permutation(ke, n)
            idx = order[jnp.arange(steps_per_epoch * pc.batch_size) % n].reshape(steps_per_epoch, pc.batch_size)
            return jax.lax.scan(step, carry, idx)

        (params, _), loss = jax.lax.scan(epoch, (params, tx.init(params)), jax.random.split(k_order, pc.epochs))
        tail = max(1, steps_per_epoch // 10)
        return params, dict(loss=loss[-1, -tail:].mean(),
                            accuracy_per_length=accuracy_per_length(params, k_eval))

    return pretrain
