"""Classifier pre-training: stratified random sequences, and that it actually teaches the classifier."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapticjax.config import Config, PretrainConfig
from hapticjax.networks import init_params, model_for_table
from hapticjax.pretrain import make_pretrain, observe, random_sequences


def test_random_sequences_are_balanced_and_uniform():
    objects, positions = random_sequences(jax.random.PRNGKey(0), 13, 500, 3, 2)
    assert positions.shape == (6500, 3, 2)
    np.testing.assert_array_equal(np.bincount(np.asarray(objects)), np.full(13, 500))
    assert float(positions.min()) >= -1 and float(positions.max()) <= 1
    np.testing.assert_allclose(np.asarray(positions).mean(), 0.0, atol=0.02)
    np.testing.assert_allclose(np.asarray(positions).std(), 1 / np.sqrt(3), rtol=0.02)


def test_observe_reads_the_table(fixture_table):
    objects = jnp.array([0, 7])
    positions = jnp.array([[[-0.667, 0.667]], [[0.667, -0.667]]])
    pressure, pose = observe(fixture_table, objects, positions)
    np.testing.assert_array_equal(pressure[0, 0], fixture_table.pressure[0, 1, 5])
    np.testing.assert_array_equal(pose[1, 0], fixture_table.pose[7, 5, 1])


def test_pretraining_teaches_the_classifier(fixture_table):
    """On the fixture table a glance shows one socket's feature exactly, so longer random sequences become
    classifiable while single glances stay ambiguous; pre-training must raise the accuracy above chance.
    Run as run.py runs it, the host loop of jitted updates (the scan's updates, the next test; XLA:CPU
    runs an update ~6x slower inside the scan: this test took ~18 s of its 28 s running the scan)."""
    from hapticjax.pretrain import run_host_loop
    cfg = Config(pretrain=PretrainConfig(sequences_per_object=300, min_len=1, max_len=3, batch_size=96, lr=3e-3, epochs=2))
    model = model_for_table(cfg.model, fixture_table)
    params = init_params(model, jax.random.PRNGKey(0))
    pre = make_pretrain(cfg, fixture_table, model, eval_per_length=60)
    untrained = make_pretrain(Config(pretrain=PretrainConfig(epochs=0, max_len=3)), fixture_table, model, eval_per_length=60).pretrain
    _, m0 = jax.jit(untrained)(jax.random.PRNGKey(1), params, fixture_table)
    new_params, m = run_host_loop(pre, jax.random.PRNGKey(1), params, fixture_table)
    acc0, acc = np.asarray(m0["accuracy_per_length"]), np.asarray(m["accuracy_per_length"])
    assert acc.shape == (3,)
    assert acc0.max() < 0.2                       # untrained: about chance (1/13)
    assert acc[-1] > 0.35 and acc[-1] > acc[0]    # longer sequences carry more information
    assert np.isfinite(float(m["loss"]))
    # the policy and value heads are not part of the pre-training objective
    for head in ("decision_head", "glance_head", "value_head"):
        for a, b in zip(jax.tree.leaves(params[head]), jax.tree.leaves(new_params[head])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_host_loop_is_the_scanned_pretraining(fixture_table):
    """run.py's host loop (pieces jitted one by one, seeds vmapped) performs the scan's updates."""
    from hapticjax.pretrain import run_host_loop
    cfg = Config(pretrain=PretrainConfig(sequences_per_object=40, max_len=3, batch_size=39, epochs=2))
    model = model_for_table(cfg.model, fixture_table)
    pre = make_pretrain(cfg, fixture_table, model, eval_per_length=20)
    keys = jax.random.split(jax.random.PRNGKey(5), 2)
    params = jax.vmap(lambda k: init_params(model, k))(keys)
    host, hm = run_host_loop(pre, keys, params, fixture_table, batched=True)
    assert pre.num_steps == 2 * 14          # 2 passes x ceil(13 * 14 per length / 13 per update)
    for s in range(2):
        one = jax.tree.map(lambda x: x[s], params)
        scanned, sm = jax.jit(pre.pretrain)(keys[s], one, fixture_table)
        for a, b in zip(jax.tree.leaves(scanned), jax.tree.leaves(jax.tree.map(lambda x: x[s], host))):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
        assert float(hm["loss"][s]) == pytest.approx(float(sm["loss"]), rel=1e-4)
        np.testing.assert_allclose(np.asarray(hm["accuracy_per_length"][s]), np.asarray(sm["accuracy_per_length"]))
