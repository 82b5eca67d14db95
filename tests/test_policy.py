"""The hybrid log-probability (Eq. 4) against a direct computation, its masks, sampling and mode."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapticjax import policy as P


def direct_log_prob(logits, mean, log_sigma, decision, glance):
    """log softmax(logits)[decision] + sum_i log N(glance_i | mean_i, sigma_i), written out by hand."""
    logits = np.asarray(logits, np.float64)
    lse = math.log(sum(math.exp(v) for v in logits))
    lp_d = logits[decision] - lse
    lp_g = 0.0
    for a, m, ls in zip(glance, mean, log_sigma):
        s = math.exp(ls)
        lp_g += -0.5 * ((a - m) / s) ** 2 - math.log(s * math.sqrt(2 * math.pi))
    return lp_d, lp_g


@pytest.mark.parametrize("decision", [P.GLANCE, P.STOP])
def test_log_prob_matches_direct_computation(decision):
    rng = np.random.default_rng(0)
    for _ in range(5):
        logits, mean, ls = rng.normal(size=2), np.tanh(rng.normal(size=2)), rng.normal(size=2) * 0.5
        glance = rng.normal(size=2)
        dist = P.HybridDist(jnp.asarray(logits, jnp.float32), jnp.asarray(mean, jnp.float32), jnp.asarray(ls, jnp.float32))
        lp_d, lp_g = direct_log_prob(logits, mean, ls, decision, glance)
        assert float(P.decision_log_prob(dist, jnp.int32(decision))) == pytest.approx(lp_d, rel=1e-5, abs=1e-5)
        assert float(P.glance_log_prob(dist, jnp.asarray(glance, jnp.float32))) == pytest.approx(lp_g, rel=1e-5, abs=1e-5)
        full = float(P.log_prob(dist, jnp.int32(decision), jnp.asarray(glance, jnp.float32)))
        # Eq. 4 on GLANCE; on STOP the never-executed glance carries no log-probability
        expect = lp_d + lp_g if decision == P.GLANCE else lp_d
        assert full == pytest.approx(expect, rel=1e-5, abs=1e-5)
        forced = float(P.log_prob(dist, jnp.int32(decision), jnp.asarray(glance, jnp.float32), decision_forced=True))
        assert forced == pytest.approx(expect - lp_d, rel=1e-5, abs=1e-5)


def test_log_prob_gradient_is_sum_of_both_scores():
    """grad log pi = grad log pi_d + grad log pi_g (the identity under Eq. 4)."""
    dist = P.HybridDist(jnp.array([0.3, -0.2]), jnp.array([0.1, -0.4]), jnp.array([-0.5, -0.7]))
    glance = jnp.array([0.2, 0.0])
    g = jax.grad(lambda d: P.log_prob(d, jnp.int32(P.GLANCE), glance))(dist)
    gd = jax.grad(lambda d: P.decision_log_prob(d, jnp.int32(P.GLANCE)))(dist)
    gg = jax.grad(lambda d: P.glance_log_prob(d, glance))(dist)
    for a, b, c in zip(jax.tree.leaves(g), jax.tree.leaves(gd), jax.tree.leaves(gg)):
        np.testing.assert_allclose(a, b + c, rtol=1e-6, atol=1e-7)


def test_sample_statistics_and_mode():
    n = 40000
    logits = jnp.broadcast_to(jnp.array([0.0, jnp.log(3.0)]), (n, 2))   # P(STOP) = 3/4
    mean = jnp.broadcast_to(jnp.array([0.5, -0.25]), (n, 2))
    dist = P.HybridDist(logits, mean, jnp.log(jnp.array([0.2, 0.1])))
    d, g = P.sample(jax.random.PRNGKey(0), dist)
    assert float(jnp.mean(d == P.STOP)) == pytest.approx(0.75, abs=0.01)
    np.testing.assert_allclose(np.asarray(g.mean(0)), [0.5, -0.25], atol=0.005)
    np.testing.assert_allclose(np.asarray(g.std(0)), [0.2, 0.1], rtol=0.03)
    md, mg = P.mode(dist)
    assert bool(jnp.all(md == P.STOP)) and bool(jnp.all(mg == mean))


def test_entropy_of_uniform_decision():
    dist = P.HybridDist(jnp.zeros(2), jnp.zeros(2), jnp.zeros(2))
    h_d, h_g = P.entropy(dist)
    assert float(h_d) == pytest.approx(math.log(2), rel=1e-6)
    assert float(h_g) == pytest.approx(2 * 0.5 * (1 + math.log(2 * math.pi)), rel=1e-6)


def test_log_barrier_keeps_pushing_a_dying_stop_back():
    """The entropy bonus cannot revive STOP once its probability is ~0 (its gradient on the STOP logit
    vanishes with it; measured: a seed stuck at 10 glances for 200 epochs); the log-barrier's is 1/2 - p."""
    for gap in (2.0, 8.0, 16.0):
        logits = jnp.array([0.0, -gap])   # [GLANCE, STOP]: P(STOP) = sigmoid(-gap)
        p_stop = float(jax.nn.sigmoid(-gap))
        barrier = lambda l: P.decision_log_barrier(P.HybridDist(l, jnp.zeros(2), jnp.zeros(2)))
        entropy = lambda l: P.entropy(P.HybridDist(l, jnp.zeros(2), jnp.zeros(2)))[0]
        g_bar = jax.grad(barrier)(logits)
        g_ent = jax.grad(entropy)(logits)
        assert float(g_bar[P.STOP]) == pytest.approx(0.5 - p_stop, rel=1e-4)
        assert float(g_ent[P.STOP]) == pytest.approx(p_stop * (1 - p_stop) * gap, rel=1e-3)
        if gap >= 8:
            assert float(g_bar[P.STOP]) > 100 * float(g_ent[P.STOP])
    assert float(P.decision_log_barrier(P.HybridDist(jnp.zeros(2), jnp.zeros(2), jnp.zeros(2)))) == pytest.approx(
        math.log(0.5), rel=1e-6)


def test_capped_glance_entropy_stops_pushing_above_the_cap():
    from hapticjax.policy import HybridDist, glance_entropy
    d = lambda ls: HybridDist(jnp.zeros((2,)), jnp.zeros((2,)), jnp.asarray(ls, jnp.float32))
    grad = lambda ls, cap: np.asarray(jax.grad(lambda x: glance_entropy(d(x), cap))(jnp.asarray(ls, jnp.float32)))
    np.testing.assert_allclose(grad([-2.0, 1.0], None), [1.0, 1.0])
    np.testing.assert_allclose(grad([-2.0, 1.0], 0.5), [1.0, 0.0])      # ln 0.5 = -0.69: the second is above
    uncapped = float(glance_entropy(d([-2.0, -1.0])))
    assert float(glance_entropy(d([-2.0, -1.0]), 0.5)) == pytest.approx(uncapped)
    assert uncapped == pytest.approx(-3.0 + 1.0 + np.log(2 * np.pi))
