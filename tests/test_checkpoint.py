"""Orbax round trip of a full training state (parameters and optax state)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapticjax import checkpoint as C
from hapticjax.config import Config
from hapticjax.networks import init_params, model_for_table
from hapticjax.train import TrainState, make_optimizer


def make_state(fixture_table, key):
    cfg = Config()
    params = init_params(model_for_table(cfg.model, fixture_table), key)
    tx = make_optimizer(cfg)
    state = TrainState(params, tx.init(params))
    # one real update so the Adam moments are non-trivial
    grads = jax.tree.map(lambda p: jnp.ones_like(p) * 0.1, params)
    upd, opt = tx.update(grads, state.opt_state, params)
    return TrainState(jax.tree.map(lambda p, u: p + u, params, upd), opt)


def test_save_restore_round_trip(tmp_path, fixture_table):
    state = make_state(fixture_table, jax.random.PRNGKey(0))
    mngr = C.manager(tmp_path)
    assert C.latest_step(mngr) is None
    with pytest.raises(FileNotFoundError):
        C.restore(mngr, state)
    C.save(mngr, 3, state)
    C.save(mngr, 7, jax.tree.map(lambda x: x * 2 if x.dtype == jnp.float32 else x, state))
    template = make_state(fixture_table, jax.random.PRNGKey(1))   # same structure, other values
    restored, step = C.restore(C.manager(tmp_path), template, step=3)
    assert step == 3
    assert jax.tree.structure(restored) == jax.tree.structure(state)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(state)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    latest, step = C.restore(C.manager(tmp_path), template)
    assert step == 7
    np.testing.assert_array_equal(np.asarray(latest.params["g0"]), 2 * np.asarray(state.params["g0"]))


def test_a_checkpoint_of_another_structure_is_refused_before_any_restore(tmp_path, fixture_table, monkeypatch):
    """A restore that fails half-way (another hidden size, say) leaves orbax's reading coroutines
    unawaited (pytest's unraisable-exception warnings); the metadata is compared first and names the leaf."""
    state = make_state(fixture_table, jax.random.PRNGKey(0))
    C.save(C.manager(tmp_path), 1, state)
    cfg = Config()
    small = dataclasses.replace(cfg.model, hidden=cfg.model.hidden // 2)
    params = init_params(model_for_table(small, fixture_table), jax.random.PRNGKey(1))
    other = TrainState(params, make_optimizer(cfg).init(params))
    for mngr in (C.manager(tmp_path), C.reader(C.checkpoint_dir(tmp_path))):
        monkeypatch.setattr(mngr, "restore", lambda *a, **k: pytest.fail("a restore was started"))
        with pytest.raises(ValueError, match=r"the checkpoint has shape \(.*\) float32, expected shape"):
            C.restore(mngr, other)
    C.check_matches(C.reader(C.checkpoint_dir(tmp_path)), state, 1)     # the same structure passes
