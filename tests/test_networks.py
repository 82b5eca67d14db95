"""Model shapes and the properties the paper relies on: bounded glance means, a learnable g0, step-wise
and whole-sequence encodings that agree, and a Transformer that ignores padding."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapticjax.config import ModelConfig
from hapticjax.networks import HapticModel, init_params, make_model, model_for_table


@pytest.fixture(params=["lstm", "transformer"])
def model_and_params(request):
    m = make_model(ModelConfig(seq=request.param), num_classes=13)
    return m, init_params(m, jax.random.PRNGKey(0))


def test_embedding_and_heads_shapes(model_and_params):
    m, p = model_and_params
    pressure = jax.random.uniform(jax.random.PRNGKey(1), (3, 5, 16, 16))
    pose = jax.random.normal(jax.random.PRNGKey(2), (3, 5, 7))
    g = m.apply({"params": p}, pressure, pose, method=HapticModel.embed)
    assert g.shape == (3, 5, 64)
    h = m.apply({"params": p}, g, jnp.array([1, 3, 5]), method=HapticModel.encode)
    heads = m.apply({"params": p}, h * 100.0, method=HapticModel.heads)
    assert heads.cls_logits.shape == (3, 13) and heads.decision_logits.shape == (3, 2)
    m_comp = ModelConfig().glance_grid ** 2     # the default mixture glance: one mean per component
    assert heads.glance_mean.shape == ((3, m_comp, 2) if m_comp else (3, 2)) and heads.value.shape == (3,)
    assert float(jnp.abs(heads.glance_mean).max()) <= 1.0
    assert m.apply({"params": p}, method=HapticModel.log_sigma).shape == (2,)
    # conv stack: 16x16 -> 8 maps of 4x4 = 128 features into the pressure MLP
    assert p["embedding"]["MLP_0"]["Dense_0"]["kernel"].shape[0] == 128


def test_stepwise_equals_whole_sequence(model_and_params):
    m, p = model_and_params
    gs = jax.random.normal(jax.random.PRNGKey(3), (4, 6, 64))
    lengths = jnp.array([0, 1, 4, 6])
    h = m.apply({"params": p}, gs, lengths, method=HapticModel.encode)
    carry, ht = m.apply({"params": p}, (4,), 7, method=HapticModel.begin)
    steps = [ht]
    for t in range(6):
        carry, ht = m.apply({"params": p}, carry, gs[:, t], method=HapticModel.advance)
        steps.append(ht)
    for i, n in enumerate(np.asarray(lengths)):
        np.testing.assert_allclose(h[i], steps[n][i], rtol=1e-5, atol=1e-5)


def test_transformer_ignores_padding():
    m = make_model(ModelConfig(seq="transformer"), num_classes=13)
    p = init_params(m, jax.random.PRNGKey(0))
    gs = jax.random.normal(jax.random.PRNGKey(4), (2, 8, 64))
    lengths = jnp.array([2, 5])
    garbage = gs.at[0, 2:].set(1e3).at[1, 5:].set(-7.0)
    h1 = m.apply({"params": p}, gs, lengths, method=HapticModel.encode)
    h2 = m.apply({"params": p}, garbage, lengths, method=HapticModel.encode)
    np.testing.assert_allclose(h1, h2, rtol=1e-6, atol=1e-6)
    # ...and padding is not a no-op by accident: the valid glances do change h
    h3 = m.apply({"params": p}, gs.at[1, 0].set(3.0), lengths, method=HapticModel.encode)
    assert float(jnp.abs(h3[1] - h1[1]).max()) > 1e-3
    # the rollout's buffer has the same property: slots past `length` are never attended to
    carry, _ = m.apply({"params": p}, (2,), 8, method=HapticModel.begin)
    buf, length = carry
    _, ha = m.apply({"params": p}, (buf, length), gs[:, 0], method=HapticModel.advance)
    _, hb = m.apply({"params": p}, (buf.at[:, 3:].set(50.0), length), gs[:, 0], method=HapticModel.advance)
    np.testing.assert_allclose(ha, hb, rtol=1e-6, atol=1e-6)


def test_g0_is_learnable_and_starts_the_sequence(model_and_params):
    m, p = model_and_params
    def first_logits(params):
        _, h0 = m.apply({"params": params}, (1,), 4, method=HapticModel.begin)
        return m.apply({"params": params}, h0, method=HapticModel.heads).cls_logits.sum()
    grad = jax.grad(first_logits)(p)
    assert float(jnp.abs(grad["g0"]).sum()) > 0.0


def test_value_head_does_not_shape_the_representation(model_and_params):
    m, p = model_and_params
    g = jax.random.normal(jax.random.PRNGKey(5), (2, 3, 64))
    def value(params):
        h = m.apply({"params": params}, g, jnp.array([3, 3]), method=HapticModel.encode)
        return m.apply({"params": params}, h, method=HapticModel.heads).value.sum()
    grad = jax.grad(value)(p)
    assert float(sum(jnp.abs(x).sum() for x in jax.tree.leaves(grad["sequence"]))) == 0.0
    assert float(sum(jnp.abs(x).sum() for x in jax.tree.leaves(grad["value_head"]))) > 0.0


def test_input_norm_from_table(fixture_table):
    m = model_for_table(ModelConfig(), fixture_table)
    pose = np.asarray(fixture_table.pose).reshape(-1, 7)
    assert m.pose_mean[2] == pytest.approx(pose[:, 2].mean(), rel=1e-5)
    assert m.pose_scale[0] == pytest.approx(1.0 / pose[:, 0].std(), rel=1e-4)
    assert m.pose_scale[3] == pytest.approx(1e3)   # constant quaternion component: floored std


def test_orthogonal_init_and_vmapped_init():
    from hapticjax.networks import orthogonal_gram_schmidt
    q = orthogonal_gram_schmidt(jax.random.PRNGKey(0), (64, 256))
    np.testing.assert_allclose(q @ q.T, np.eye(64), atol=1e-5)
    q = orthogonal_gram_schmidt(jax.random.PRNGKey(1), (20, 5))
    np.testing.assert_allclose(q.T @ q, np.eye(5), atol=1e-5)
    # seeds vmap through the whole model's init (flax's LAPACK-based default hung here)
    m = make_model(ModelConfig(), 13)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2))
    p = jax.jit(jax.vmap(lambda k: init_params(m, k)))(keys)
    assert p["g0"].shape == (2, 64) and not np.allclose(p["g0"][0], p["g0"][1])


def test_initializers_are_traced_once_per_shape_and_give_the_inline_values(monkeypatch):
    """flax checks every parameter's shape on each `self.param` of an apply with an eval_shape of its
    initializer; the LSTM's recurrent kernels are read at every unrolled step, and its Gram-Schmidt
    (a fori_loop over random normal rows) was traced again each time (~10 s of a tiny run's ~40 s).
    Jitted, it is traced once per shape: a second trace of the model over a sequence draws no random
    normal at all (it drew 12 here before), and the values are the inline ones."""
    import flax.linen as nn

    from hapticjax import networks as N
    # the same values inside a jit (the nested cached call) and eagerly (the initializer itself)
    in_jit = lambda f, *a: jax.jit(lambda k: f(k, *a))(jax.random.PRNGKey(4))
    np.testing.assert_array_equal(in_jit(N.orthogonal_gram_schmidt, (8, 32)), in_jit(N._gram_schmidt, (8, 32), jnp.float32))
    np.testing.assert_array_equal(in_jit(N.LECUN_NORMAL, (7, 9)), in_jit(nn.initializers.lecun_normal(), (7, 9)))
    np.testing.assert_array_equal(N.LECUN_NORMAL(jax.random.PRNGKey(5), (7, 9)),
                                  nn.initializers.lecun_normal()(jax.random.PRNGKey(5), (7, 9)))
    m = make_model(ModelConfig(), 13)
    params = init_params(m, jax.random.PRNGKey(0))
    encode = lambda t: m.apply({"params": params}, t, jnp.array([6]), method=HapticModel.encode)
    tokens = jnp.zeros((1, 6, ModelConfig().hidden))
    jax.make_jaxpr(encode)(tokens)
    draws = []
    normal = jax.random.normal
    monkeypatch.setattr(jax.random, "normal", lambda *a, **k: draws.append(1) or normal(*a, **k))
    jax.make_jaxpr(lambda t: encode(t))(tokens)   # traced again: 6 steps x 2 layers of shape checks
    assert draws == []
    # traced_once itself: an initializer checked three times (three fresh eval_shapes, as flax does) runs
    # its Python once
    calls = []
    init = N.traced_once(lambda k, shape, dtype: calls.append(shape) or nn.initializers.lecun_normal()(k, shape, dtype))
    for _ in range(3):
        jax.eval_shape(lambda: init(jax.random.key(0), (5, 3), jnp.float32))
    assert calls == [(5, 3)]


def test_max_pool_matches_flax():
    import flax.linen as nn
    from hapticjax.networks import max_pool_2x2
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 16, 16, 8))
    np.testing.assert_array_equal(max_pool_2x2(x), nn.max_pool(x, (2, 2), strides=(2, 2)))


def test_sigma_floor_starts_at_the_initial_sigma_and_never_goes_below():
    from hapticjax.config import ConfigError
    cfg = ModelConfig(sigma_min=0.2)
    m = make_model(cfg, num_classes=13)
    p = init_params(m, jax.random.PRNGKey(0))
    sigma = lambda params: np.exp(np.asarray(m.apply({"params": params}, method=HapticModel.log_sigma)))
    np.testing.assert_allclose(sigma(p), np.exp(cfg.init_log_sigma), rtol=1e-5)
    for v in (-60.0, -5.0, 3.0):   # however far the learned parameter goes down, sigma stays above 0.2
        s = sigma({**p, "log_sigma": jnp.full((2,), v)})
        assert np.all(s >= 0.2 * (1 - 1e-6)) and np.all(s <= 0.2 + np.exp(v) + 1e-6)
    # without a floor the parameter is ln sigma itself (the paper's)
    m0 = make_model(ModelConfig(), num_classes=13)
    p0 = init_params(m0, jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(m0.apply({"params": {**p0, "log_sigma": jnp.full((2,), -5.0)}},
                                                   method=HapticModel.log_sigma)), -5.0)
    with pytest.raises(ConfigError, match="sigma_min"):
        ModelConfig(sigma_min=0.6)      # above exp(-0.7) = 0.497
    with pytest.raises(ConfigError, match="sigma_min"):
        ModelConfig(sigma_min=-0.1)


def test_state_sigma_stays_within_its_range_of_the_shared_part():
    """However large the sigma head's output, sigma(s) stays within [1/8, 8] x the shared sigma (a
    glance entropy bonus once drove an unbounded head to sigma ~1e32)."""
    from hapticjax.networks import STATE_SIGMA_RANGE
    m = make_model(ModelConfig(state_sigma=True), num_classes=13)
    p = init_params(m, jax.random.PRNGKey(0))
    big = jax.tree.map(lambda x: x * 1e4, p["sigma_head"])
    h = jax.random.normal(jax.random.PRNGKey(5), (50, 64))
    ls = m.apply({"params": {**p, "sigma_head": big}}, h, method=HapticModel.heads).glance_log_sigma
    off = np.asarray(ls) - np.asarray(p["log_sigma"])
    assert np.all(np.abs(off) <= STATE_SIGMA_RANGE + 1e-5) and np.abs(off).max() > 0.9 * STATE_SIGMA_RANGE


def test_both_convolutions_are_flax_conv_with_its_parameters_alone_and_under_a_row_vmap():
    """Conv3x3 (shifted slices, or lax's convolution) is nn.Conv(features, (3, 3), "SAME"): the same
    parameter names, shapes and initial values (so checkpoints of either load), the same outputs, and
    under a vmap over rows with their own kernels (the b-sweep's rows) each row's own convolution."""
    import flax.linen as nn

    from hapticjax.networks import Conv3x3
    x = jax.random.normal(jax.random.PRNGKey(1), (6, 16, 16, 3))
    ref = nn.Conv(8, (3, 3), padding="SAME")
    p = ref.init(jax.random.PRNGKey(0), x)
    for shifted in (True, False):
        conv = Conv3x3(8, shifted)
        mine = conv.init(jax.random.PRNGKey(0), x)
        assert jax.tree.structure(mine) == jax.tree.structure(p)
        for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(p)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_allclose(conv.apply(p, x), ref.apply(p, x), atol=2e-6)
        rows = jax.vmap(lambda k: ref.init(k, x))(jax.random.split(jax.random.PRNGKey(2), 3))
        xs = jax.random.normal(jax.random.PRNGKey(3), (3,) + x.shape)
        want = jnp.stack([ref.apply(jax.tree.map(lambda a: a[r], rows), xs[r]) for r in range(3)])
        np.testing.assert_allclose(jax.vmap(conv.apply)(rows, xs), want, atol=2e-6)


def test_the_model_keeps_its_parameter_tree_whichever_convolution_it_uses(model_and_params):
    """HapticModel's shifted_conv changes how the embedding computes, not its parameters: one tree, one
    embedding (within float rounding), so the pre-training (lax's convolution for one seed) hands its
    parameters to the rollout (shifted slices)."""
    m, p = model_and_params
    other = m.clone(shifted_conv=not m.shifted_conv)
    assert jax.tree.structure(init_params(other, jax.random.PRNGKey(0))) == jax.tree.structure(p)
    assert set(p["embedding"]) >= {"Conv_0", "Conv_1"}
    pressure = jax.random.uniform(jax.random.PRNGKey(1), (3, 5, 16, 16))
    pose = jax.random.normal(jax.random.PRNGKey(2), (3, 5, 7))
    g = [mm.apply({"params": p}, pressure, pose, method=HapticModel.embed) for mm in (m, other)]
    np.testing.assert_allclose(g[0], g[1], atol=1e-5)


def test_the_transformer_blocks_keep_their_parameter_names():
    """Checkpoints name the feed-forward layers by flax's auto-names, given in the order the modules are
    made: Dense_0 is the output layer (made first), Dense_1 the hidden one. Making the hidden layer
    first (an innocent-looking reflow of that line) would swap them and break every saved Transformer."""
    c = ModelConfig(seq="transformer")
    block = init_params(make_model(c, 13), jax.random.PRNGKey(0))["sequence"]["block0"]
    assert block["Dense_0"]["kernel"].shape == (c.ff_hidden, c.hidden)
    assert block["Dense_1"]["kernel"].shape == (c.hidden, c.ff_hidden)
