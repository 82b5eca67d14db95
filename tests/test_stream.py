"""Auto-reset episode streams: returns across episode boundaries, the unbiased truncation, masking, and
that the stream rollout estimates the same episode statistics and learns like the episodic one."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapticjax import env as E
from hapticjax import stream
from hapticjax.config import Config, ConfigError, EnvConfig, ModelConfig, PretrainConfig, TrainConfig
from hapticjax.networks import init_params, model_for_table
from hapticjax.train import episode_stats, make_train, rollout


def test_returns_follow_episode_boundaries():
    # one slot, steps 0..4: step 0 starts episode 1 (B), A glances at 1, stops at 2 (B starts episode 2),
    # A stops at 3 (B starts episode 3), A glances at 4 (window ends).
    a_stop = jnp.array([[0], [0], [1], [1], [0]], bool)
    a_reward = jnp.array([[0.0], [-0.1], [1.0], [-1.0], [-0.1]])
    b_reward = jnp.array([[-0.1], [0.0], [-0.1], [-0.1], [0.0]])
    traj = stream.StreamTrajectory(**{f.name: jnp.zeros((5, 1)) for f in dataclasses.fields(stream.StreamTrajectory)}
                                   ).replace(a_stop=a_stop, a_reward=a_reward, b_reward=b_reward)
    g_a, g_b = stream.returns(traj, 1.0)
    # episode 1: B0 (-0.1), A1 (-0.1), A2 stop (+1) -> G(B0) = 0.8, G(A1) = 0.9, G(A2) = 1
    assert float(g_b[0, 0]) == pytest.approx(0.8) and float(g_a[1, 0]) == pytest.approx(0.9)
    assert float(g_a[2, 0]) == pytest.approx(1.0)
    # episode 2: B2 (-0.1), A3 stop (-1) -> G(B2) = -1.1; episode 3 is cut by the window
    assert float(g_b[2, 0]) == pytest.approx(-1.1) and float(g_a[3, 0]) == pytest.approx(-1.0)
    g_a, g_b = stream.returns(traj, 0.5)
    assert float(g_b[0, 0]) == pytest.approx(-0.1 + 0.5 * (-0.1 + 0.5 * 1.0))


def _stream(table, env_cfg, slots, steps, key=1, params_key=0):
    model = model_for_table(ModelConfig(), table)
    params = init_params(model, jax.random.PRNGKey(params_key))
    env_params = E.make_params(env_cfg)
    traj = jax.jit(lambda p, k: stream.rollout(model, p, k, env_params, table, slots, steps, env_cfg.horizon))(
        params, jax.random.PRNGKey(key))
    return model, params, env_params, traj


def test_fixed_n_stream_counts_exactly(fixture_table):
    """Fixed N = 2: episodes start every 2 steps; with 12 steps and horizon 2 the starts 0, 2, .., 8 are
    complete (cutoff 9), the one at 10 is not and is excluded."""
    cfg = EnvConfig(fixed_n=2, n_max=10)
    _, _, env_params, traj = _stream(fixture_table, cfg, slots=8, steps=12)
    assert stream.cutoff(12, 2) == 9
    np.testing.assert_array_equal(np.asarray(traj.b_begin[:, 0]), [1, 0] * 6)
    np.testing.assert_array_equal(np.asarray(traj.b_include[:, 0]), [1, 0] * 5 + [0, 0])
    st = stream.episode_stats(traj)
    assert float(st["episodes"]) == 8 * 5
    assert float(st["glances"]) == pytest.approx(2.0)
    # every included episode: 2 glances at p, then r_c
    np.testing.assert_allclose(float(st["reward"]), 2 * float(env_params.penalty) + (2 * float(st["accuracy"]) - 1),
                               rtol=1e-5)


def test_stream_statistics_match_episodic_rollout(fixture_table):
    """An untrained policy (STOP about half the time, lengths 1..N_max): the included stream episodes
    have the episodic rollout's accuracy, length and return (a biased truncation, e.g. counting the
    episodes that happen to finish in the window, shortens them)."""
    cfg = EnvConfig(n_max=6)
    model, params, env_params, traj = _stream(fixture_table, cfg, slots=512, steps=28)
    st = stream.episode_stats(traj)
    n = float(st["episodes"])
    assert n > 2000
    ep = jax.jit(lambda p, k: episode_stats(rollout(model, p, k, env_params, fixture_table, 4096, cfg.horizon)))(
        params, jax.random.PRNGKey(2))
    assert 1.3 < float(ep["glances"]) < 5.5                 # variable lengths, not all forced
    se = 2.5 / np.sqrt(min(n, 4096))                        # glance-count std <= 2.5 here
    assert abs(float(st["glances"]) - float(ep["glances"])) < 4 * se
    assert abs(float(st["accuracy"]) - float(ep["accuracy"])) < 4 * 0.5 / np.sqrt(min(n, 4096))
    assert abs(float(st["reward"]) - float(ep["reward"])) < 4 * 1.1 / np.sqrt(min(n, 4096))


def test_excluded_decisions_contribute_nothing(fixture_table):
    cfg = EnvConfig(n_max=4)
    _, _, _, traj = _stream(fixture_table, cfg, slots=16, steps=12)
    clean_total, clean = stream.losses(traj, 1.0, 0.5, 1.0, 0.01, 0.02)
    ia, ib = traj.a_include, traj.b_include
    assert 0 < float(ia.mean()) < 1 and 0 < float(ib.sum())
    for garbage in (1e6, jnp.nan):
        bad = traj.replace(a_reward=jnp.where(ia, traj.a_reward, garbage), a_log_prob=jnp.where(ia, traj.a_log_prob, garbage),
                           a_value=jnp.where(ia, traj.a_value, garbage), a_cls_ce=jnp.where(ia, traj.a_cls_ce, garbage),
                           a_entropy=jnp.where(ia, traj.a_entropy, garbage),
                           a_barrier=jnp.where(ia, traj.a_barrier, garbage),
                           b_reward=jnp.where(ib, traj.b_reward, garbage), b_log_prob=jnp.where(ib, traj.b_log_prob, garbage),
                           b_value=jnp.where(ib, traj.b_value, garbage))
        total, parts = stream.losses(bad, 1.0, 0.5, 1.0, 0.01, 0.02)
        assert float(total) == pytest.approx(float(clean_total), rel=1e-6)
        for k in clean:
            assert float(parts[k]) == pytest.approx(float(clean[k]), rel=1e-6)


def test_excluded_decisions_get_no_gradient(fixture_table):
    """The gradient, too: with respect to every per-step quantity it is zero at excluded decisions, and
    NaN there (what a masked product would leak through where's zero cotangent) changes no gradient."""
    _, _, _, traj = _stream(fixture_table, EnvConfig(n_max=4), slots=16, steps=12)
    fields = {"a_include": ("a_reward", "a_log_prob", "a_value", "a_cls_ce", "a_entropy", "a_barrier",
                            "a_glance_entropy", "a_glance_barrier", "a_glance_sigma"),
              "b_include": ("b_reward", "b_log_prob", "b_value", "b_glance_entropy", "b_glance_barrier",
                            "b_glance_sigma")}
    @jax.jit
    def grad_of(values):
        return jax.grad(lambda v: stream.losses(traj.replace(**v), 1.0, 0.5, 1.0, 0.01, 0.02, 0.03, 0.04,
                                                adv_norm=True)[0])(values)
    clean = {f: getattr(traj, f) for group in fields.values() for f in group}
    out = {f: ~np.asarray(getattr(traj, mask)) for mask, group in fields.items() for f in group}
    grad = grad_of(clean)
    assert all(np.all(np.asarray(grad[f])[out[f]] == 0) for f in clean)
    poisoned = grad_of({f: jnp.where(out[f], jnp.nan, v) for f, v in clean.items()})
    for f in clean:
        np.testing.assert_array_equal(np.asarray(poisoned[f]), np.asarray(grad[f]), err_msg=f)


def test_stream_needs_a_forced_first_glance():
    with pytest.raises(ConfigError, match="min_glances"):
        Config(env=EnvConfig(min_glances=0), train=TrainConfig(rollout="stream"))
    with pytest.raises(ConfigError, match="stream_steps"):
        Config(train=TrainConfig(rollout="stream", stream_steps=5))
    with pytest.raises(ConfigError, match="rollout"):
        TrainConfig(rollout="compact")


def test_stream_training_learns_like_episodic(real_table):
    """The same short run as test_train's, with stream rollouts: 4 slots x 44 steps (~50 episodes per
    update early on, fewer glances later) learns as well."""
    cfg = Config(pretrain=PretrainConfig(sequences_per_object=200, max_len=4, batch_size=104),
                 train=TrainConfig(epochs=12, episodes=64, batch_size=4, rollout="stream"))
    tr = make_train(cfg, real_table)
    _, m = tr.train(jax.random.PRNGKey(0), jnp.float32(0.25))
    acc, rew = np.asarray(m["accuracy"]), np.asarray(m["reward"])
    assert np.all(np.isfinite(np.asarray(m["loss"])))
    assert np.all(np.asarray(m["episodes"]) > 200)
    assert acc[-3:].mean() > acc[0] + 0.05, acc
    assert rew[-3:].mean() > rew[0] + 0.08, rew
