"""Reward arithmetic, forced classification, fixed-N mode and observations of the pure env."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import feature_image, socket_action
from hapticjax import env as E
from hapticjax.config import EnvConfig
from hapticjax.world.objects import COMPOSITE_TABLE_I


def act(decision, glance, label=0):
    return E.Action(decision=jnp.int32(decision), glance=jnp.asarray(glance, jnp.float32), label=jnp.int32(label))


def run_episode(table, params, obj, actions):
    _, state = E.reset(jax.random.PRNGKey(0), params, table, obj)
    rewards, obs = [], []
    for i, a in enumerate(actions):
        o, state, r, done, info = E.step(jax.random.PRNGKey(i), state, a, params, table)
        rewards.append(float(r))
        obs.append(o)
    return state, rewards, obs


def test_penalty_from_b_eq2():
    p = E.make_params(EnvConfig(b=0.25, n_max=10))
    assert float(p.penalty) == pytest.approx(-0.05)
    assert EnvConfig(b=0.5, n_max=4).penalty == pytest.approx(-0.25)
    # traced b: vmap over a sweep of b gives Eq. 2 for each
    bs = jnp.array([0.1, 0.25, 0.9])
    ps = jax.vmap(lambda b: E.make_params(EnvConfig(n_max=10), b).penalty)(bs)
    np.testing.assert_allclose(ps, -(2.0 / 10) * np.asarray(bs), rtol=1e-6)
    # Eq. 1: a correct answer after N_max glances beats an instant mistake for every b in (0, 1)
    for b in (0.01, 0.5, 0.99):
        q = E.make_params(EnvConfig(b=b, n_max=10))
        assert float(q.r_correct + 10 * q.penalty) > float(q.r_wrong)


def test_glance_then_stop_rewards(fixture_table):
    params = E.make_params(EnvConfig(b=0.25, n_max=10))
    state, rewards, _ = run_episode(fixture_table, params, 3, [
        act(E.GLANCE, socket_action(0)), act(E.GLANCE, socket_action(3)), act(E.STOP, [0, 0], label=3)])
    assert rewards == pytest.approx([-0.05, -0.05, 1.0])
    assert bool(state.done) and bool(state.correct) and int(state.glances) == 2
    state, rewards, _ = run_episode(fixture_table, params, 3, [act(E.GLANCE, [0, 0]), act(E.STOP, [0, 0], label=4)])
    assert rewards == pytest.approx([-0.05, -1.0])
    assert bool(state.done) and not bool(state.correct)


def test_min_glances(fixture_table):
    # min_glances = 0: STOP before any glance classifies from g0 alone
    params = E.make_params(EnvConfig(min_glances=0))
    state, rewards, _ = run_episode(fixture_table, params, 0, [act(E.STOP, [0, 0], label=0)])
    assert rewards == [1.0] and int(state.glances) == 0 and bool(state.done)
    # default min_glances = 1: the first decision is forced to GLANCE
    params = E.make_params(EnvConfig())
    state, rewards, _ = run_episode(fixture_table, params, 0, [act(E.STOP, [0, 0], label=0)] * 2)
    assert rewards == pytest.approx([-0.05, 1.0]) and int(state.glances) == 1


def test_forced_classification_after_n_max(fixture_table):
    params = E.make_params(EnvConfig(b=0.5, n_max=3))
    actions = [act(E.GLANCE, socket_action(1), label=2)] * 6
    state, rewards, _ = run_episode(fixture_table, params, 2, actions)
    p = -(2.0 / 3) * 0.5
    # three glances, then the 4th decision is forced to classify, then the episode is over (reward 0)
    assert rewards == pytest.approx([p, p, p, 1.0, 0.0, 0.0])
    assert int(state.glances) == 3 and bool(state.done)


def test_fixed_n_mode_forces_decisions(fixture_table):
    params = E.make_params(EnvConfig(fixed_n=2))
    # STOP requests before N are overridden to GLANCE; a GLANCE request at t = N is overridden to STOP
    actions = [act(E.STOP, socket_action(0), label=5)] * 2 + [act(E.GLANCE, [0, 0], label=5)]
    state, rewards, _ = run_episode(fixture_table, params, 5, actions)
    assert rewards == pytest.approx([-0.05, -0.05, 1.0])
    assert int(state.glances) == 2
    forced, value = E.forced_decision(state.replace(glances=jnp.int32(0), done=jnp.bool_(False)), params)
    assert bool(forced) and int(value) == E.GLANCE
    dyn = E.make_params(EnvConfig())
    forced, _ = E.forced_decision(state.replace(glances=jnp.int32(2)), dyn)
    assert not bool(forced)


def test_observation_is_the_table_entry(fixture_table):
    params = E.make_params(EnvConfig())
    obj = 6
    _, _, obs = run_episode(fixture_table, params, obj, [act(E.GLANCE, socket_action(s)) for s in range(4)])
    for s, o in enumerate(obs):
        f = COMPOSITE_TABLE_I[obj][s]
        np.testing.assert_array_equal(np.asarray(o.pressure), feature_image(f))
        assert float(o.pose[2]) == pytest.approx(0.02 + 0.005 * f)
    # between sockets there is nothing to feel
    _, _, (o,) = run_episode(fixture_table, params, obj, [act(E.GLANCE, [0.0, 0.0])])
    assert float(jnp.abs(o.pressure).sum()) == 0.0


def test_object_offset_shifts_what_is_felt(fixture_table):
    cfg = EnvConfig(object_offset=0.05)
    params = E.make_params(cfg)
    # offset exactly one cell in +x: the socket's content is now felt one cell further along x
    _, state = E.reset(jax.random.PRNGKey(0), params, fixture_table, 0)
    state = state.replace(offset=jnp.array([0.05, 0.0], jnp.float32))
    shifted = socket_action(0) + jnp.array([0.05 / 0.15, 0.0])
    o = E.glance_observation(jax.random.PRNGKey(1), state, shifted, params, fixture_table)
    np.testing.assert_array_equal(np.asarray(o.pressure), feature_image(COMPOSITE_TABLE_I[0][0]))
    assert float(o.pose[0]) == pytest.approx(-0.1 + 0.05)   # world-frame position includes the offset
    # reset draws offsets within [-o, o]
    offs = jax.vmap(lambda k: E.reset(k, params, fixture_table)[1].offset)(jax.random.split(jax.random.PRNGKey(2), 200))
    assert float(jnp.abs(offs).max()) <= 0.05 and float(jnp.abs(offs).max()) > 0.04


def test_pose_noise_off_by_default_and_perturbs_when_on(fixture_table):
    assert EnvConfig().pose_noise == 0.0 and EnvConfig().object_offset == 0.0
    _, state = E.reset(jax.random.PRNGKey(0), E.make_params(EnvConfig()), fixture_table, 0)
    a = socket_action(0) + 0.04
    obs = lambda cfg, k: E.glance_observation(jax.random.PRNGKey(k), state, a, E.make_params(cfg), fixture_table)
    clean = [np.asarray(obs(EnvConfig(), k).pose) for k in range(20)]
    assert all(np.array_equal(c, clean[0]) for c in clean)
    noisy = [np.asarray(obs(EnvConfig(pose_noise=0.05), k).pose) for k in range(20)]
    assert len({tuple(n[:2]) for n in noisy}) > 1


def test_reset_draws_objects_uniformly(fixture_table):
    params = E.make_params(EnvConfig())
    objs = jax.vmap(lambda k: E.reset(k, params, fixture_table)[1].object_index)(jax.random.split(jax.random.PRNGKey(0), 13000))
    counts = np.bincount(np.asarray(objs), minlength=13)
    assert counts.min() > 850 and counts.max() < 1150


def test_step_vmaps_over_b(fixture_table):
    def episode_reward(b):
        params = E.make_params(EnvConfig(n_max=10), b)
        _, s = E.reset(jax.random.PRNGKey(0), params, fixture_table, 1)
        total = 0.0
        for a in [act(E.GLANCE, socket_action(0)), act(E.STOP, [0, 0], label=1)]:
            _, s, r, _, _ = E.step(jax.random.PRNGKey(0), s, a, params, fixture_table)
            total = total + r
        return total
    r = jax.jit(jax.vmap(episode_reward))(jnp.array([0.25, 0.5]))
    np.testing.assert_allclose(r, [1 - 0.05, 1 - 0.1], rtol=1e-6)
