"""Orbax round trip of a full training state (parameters and optax state)."""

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
