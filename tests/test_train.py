"""REINFORCE training: returns, masking, rollout bookkeeping, determinism, vmapped seeds, and that a
short real run on the MJX table learns."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapticjax import env as E
from hapticjax.config import Config, EnvConfig, ModelConfig, PretrainConfig, TrainConfig
from hapticjax.networks import init_params, model_for_table
from hapticjax.train import Trajectory, losses, make_train, returns, rollout, vmap_seeds

SMALL = Config(pretrain=PretrainConfig(sequences_per_object=40, max_len=2, batch_size=39),
               train=TrainConfig(epochs=2, episodes=40, batch_size=20))


def test_returns_are_discounted_sums():
    r = jnp.array([[-0.05], [-0.05], [1.0], [0.0]])
    np.testing.assert_allclose(returns(r, 1.0)[:, 0], [0.9, 0.95, 1.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(returns(r, 0.5)[:, 0], [-0.05 - 0.025 + 0.25, -0.05 + 0.5, 1.0, 0.0], rtol=1e-6)


def synthetic_trajectory(dead_value):
    """Two episodes over 4 decision points: episode 0 stops at t=1, episode 1 at t=3 (forced: N_max)."""
    live = jnp.array([[1, 1], [1, 1], [0, 1], [0, 1]], bool)
    stopped = jnp.array([[0, 0], [1, 0], [0, 0], [0, 1]], bool)
    forced = jnp.array([[0, 0], [0, 0], [0, 0], [0, 1]], bool)
    fill = lambda x: jnp.where(live, x, dead_value)
    free_fill = lambda x: jnp.where(live & ~forced, x, dead_value)   # a forced decision has no pi_d term
    return Trajectory(live=live, stopped=stopped, forced=forced, decision=stopped.astype(jnp.int32),
                      glance=jnp.zeros((4, 2, 2)), reward=fill(jnp.array([[-0.05, -0.05], [1.0, -0.05], [0, -0.05], [0, -1.0]])),
                      log_prob=fill(jnp.array([[-1.0, -0.5], [-0.3, -0.2], [0, -0.7], [0, -0.1]])),
                      value=fill(jnp.array([[0.5, 0.2], [0.8, 0.1], [0, 0.0], [0, -0.5]])),
                      cls_ce=fill(jnp.array([[2.0, 2.0], [0.4, 1.5], [0, 1.2], [0, 0.9]])),
                      correct=stopped, object_index=jnp.array([0, 1]),
                      decision_entropy=free_fill(jnp.array([[0.7, 0.7], [0.6, 0.5], [0, 0.4], [0, 0.3]])),
                      decision_barrier=free_fill(jnp.array([[-0.7, -0.8], [-1.0, -2.0], [0, -3.0], [0, -4.0]])),
                      glance_entropy=jnp.where(live & ~stopped, 1.2, jnp.where(live, 0.0, dead_value)),
                      glance_sigma=jnp.where(live & ~stopped, 0.3, dead_value),
                      glance_barrier=jnp.where(live & ~stopped, -2.5, jnp.where(live, -9.0, dead_value)))


def test_masked_steps_contribute_nothing_to_any_loss():
    clean_total, clean = losses(synthetic_trajectory(0.0), 1.0, 0.5, 1.0, 0.01, 0.02, 0.03, 0.04)
    for garbage in (1e6, -3.0, jnp.nan):
        total, parts = losses(synthetic_trajectory(garbage), 1.0, 0.5, 1.0, 0.01, 0.02, 0.03, 0.04)
        assert float(total) == pytest.approx(float(clean_total), rel=1e-6)
        for k in clean:
            assert float(parts[k]) == pytest.approx(float(clean[k]), rel=1e-6)
    # and the clean numbers are the hand-computed ones
    g = np.array([[0.95, -1.15], [1.0, -1.1], [0, -1.05], [0, -1.0]])
    v = np.array([[0.5, 0.2], [0.8, 0.1], [0, 0.0], [0, -0.5]])
    lp = np.array([[-1.0, -0.5], [-0.3, -0.2], [0, -0.7], [0, -0.1]])
    live = np.array([[1, 1], [1, 1], [0, 1], [0, 1]], bool)
    assert float(clean["policy_loss"]) == pytest.approx(-(lp * (g - v))[live].sum() / 2, rel=1e-5)
    assert float(clean["value_loss"]) == pytest.approx(((v - g) ** 2)[live].mean(), rel=1e-5)
    assert float(clean["cls_loss"]) == pytest.approx((0.4 + 0.9) / 2, rel=1e-6)
    assert float(clean["decision_entropy"]) == pytest.approx((0.7 + 0.7 + 0.6 + 0.5 + 0.4) / 2, rel=1e-6)
    assert float(clean["decision_barrier"]) == pytest.approx(-(0.7 + 0.8 + 1.0 + 2.0 + 3.0) / 2, rel=1e-6)
    # executed glances: episode 0 at t = 0, episode 1 at t = 0, 1, 2
    assert float(clean["glance_entropy"]) == pytest.approx(4 * 1.2 / 2, rel=1e-6)
    assert float(clean["glance_sigma"]) == pytest.approx(0.3, rel=1e-6)
    # the mixture's component barrier counts at executed glances only (a STOP's glance is never executed)
    assert float(clean["glance_barrier"]) == pytest.approx(4 * -2.5 / 2, rel=1e-6)
    total = (clean["policy_loss"] + 0.5 * clean["value_loss"] + clean["cls_loss"] - 0.01 * clean["decision_entropy"]
             - 0.02 * clean["decision_barrier"] - 0.03 * clean["glance_entropy"] - 0.04 * clean["glance_barrier"])
    assert float(clean_total) == pytest.approx(float(total), rel=1e-6)


def test_loss_gradient_ignores_dead_steps(fixture_table):
    """Through a real rollout: the loss's gradient with respect to every per-step quantity is zero at the
    padded steps of finished episodes, and poisoning those steps (NaN) changes neither the loss nor any
    gradient (jnp.where masking, not a product: a NaN times 0 would leak into both)."""
    cfg = EnvConfig(n_max=4)
    model = model_for_table(ModelConfig(), fixture_table)
    params = init_params(model, jax.random.PRNGKey(0))
    env_params = E.make_params(cfg)
    traj = jax.jit(lambda p, t: rollout(model, p, jax.random.PRNGKey(1), env_params, t, 32, cfg.horizon))(
        params, fixture_table)
    assert 0 < float(traj.live.mean()) < 1      # some episodes stopped before the horizon
    # every episode classifies exactly once, and dead steps carry no reward
    assert np.all(np.asarray((traj.live & traj.stopped).sum(0)) == 1)
    assert float(jnp.abs(jnp.where(traj.live, 0.0, traj.reward)).sum()) == 0.0
    # episode return = r_c + glances * p
    glances = (traj.live & ~traj.stopped).sum(0)
    rc = jnp.where((traj.live & traj.stopped & traj.correct).any(0), 1.0, -1.0)
    np.testing.assert_allclose((traj.reward * traj.live).sum(0), rc + glances * env_params.penalty, rtol=1e-5, atol=1e-6)

    fields = ("reward", "log_prob", "value", "cls_ce", "decision_entropy", "decision_barrier", "glance_entropy",
              "glance_barrier", "glance_sigma")
    @jax.jit
    def loss_and_grad(values):
        return jax.value_and_grad(lambda v: losses(traj.replace(**v), 1.0, 0.5, 1.0, 0.01, 0.02, 0.03, 0.04,
                                                   adv_norm=True)[0])(values)
    clean = {f: getattr(traj, f) for f in fields}
    dead = ~np.asarray(traj.live)
    loss, grad = loss_and_grad(clean)
    assert any(np.abs(np.asarray(grad[f])[~dead]).sum() > 0 for f in fields)   # the live steps do count
    for f in fields:
        assert np.all(np.asarray(grad[f])[dead] == 0), f
    poisoned_loss, poisoned_grad = loss_and_grad({f: jnp.where(dead, jnp.nan, v) for f, v in clean.items()})
    assert float(poisoned_loss) == float(loss)
    for f in fields:
        np.testing.assert_array_equal(np.asarray(poisoned_grad[f]), np.asarray(grad[f]))


@pytest.fixture(scope="module")
def small(fixture_table):
    """SMALL's trainer on the fixture table, made once for the module: its jitted train, epoch and init
    trace once for the tests that call them."""
    return make_train(SMALL, fixture_table)


def test_same_seed_identical_metrics_and_seeds_differ(small):
    tr = small
    b = jnp.float32(0.25)
    s1, m1 = tr.train(jax.random.PRNGKey(3), b)
    s2, m2 = tr.train(jax.random.PRNGKey(3), b)
    for k in m1:
        np.testing.assert_array_equal(np.asarray(m1[k]), np.asarray(m2[k]))
    for a, c in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s2.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    _, m3 = tr.train(jax.random.PRNGKey(4), b)
    assert not np.array_equal(np.asarray(m1["loss"]), np.asarray(m3["loss"]))


def test_vmapped_seeds_equal_seeds_one_by_one(small, fixture_table):
    """run.py's seed-vmapped epoch (what a run of several seeds trains with; the program the skip-branch
    test below lowers) from every seed's own parameters equals each seed's epoch alone. The vmapped
    pre-training: test_pretrain's batched host loop against each seed's scan. The vmapped whole
    train_fn (the b sweep's --no-share-pretrain path) is compared in the sweep's test with the sweep's
    shared path, whose pre-training and epochs are vmapped as these two tests check; no test compiles
    it against train_fn seed by seed any more (35 s of compiling on the 2-core CPU)."""
    from hapticjax import run
    from hapticjax.train import TrainState
    trainer, fresh, epoch_jit, _, _ = run._programs(dataclasses.replace(SMALL, seeds=2), fixture_table, False)
    b = jnp.float32(0.25)
    params, _ = fresh(jax.random.split(jax.random.PRNGKey(0), 2), fixture_table)
    states = TrainState(params=params, opt_state=jax.vmap(trainer.tx.init)(params))
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    sv, mv = epoch_jit(states, keys, b, fixture_table)
    for i in range(2):
        si, mi = small.epoch(jax.tree.map(lambda x: x[i], states), keys[i], b)
        for k in ("accuracy", "glances", "reward", "loss"):
            np.testing.assert_allclose(np.asarray(mv[k][i]), np.asarray(mi[k]), rtol=2e-4, atol=2e-5, err_msg=k)
        for a, c in zip(jax.tree.leaves(sv.params), jax.tree.leaves(si.params)):
            np.testing.assert_allclose(np.asarray(a[i]), np.asarray(c), rtol=2e-4, atol=2e-5)
    assert not np.allclose(np.asarray(mv["loss"][0]), np.asarray(mv["loss"][1]))   # two seeds, two runs


def test_b_is_traced_and_vmaps(small):
    tr = small
    state, _ = tr.init(jax.random.PRNGKey(0))
    _, m = jax.vmap(tr.epoch, in_axes=(None, None, 0))(state, jax.random.PRNGKey(1), jnp.array([0.1, 0.9]))
    # same episodes' first update, different penalty: the reward of the first batch differs by the glance cost
    assert m["reward"].shape == (2,) and float(m["reward"][0]) != float(m["reward"][1])


def test_short_real_training_raises_reward_and_accuracy(real_table):
    """12 epochs x 400 episodes on the MJX grid-7 table: the early phase of Fig. 6, where the policy
    learns to glance at informative places and the classifier improves on its sequences."""
    cfg = Config(pretrain=PretrainConfig(sequences_per_object=200, max_len=4, batch_size=104),
                 train=TrainConfig(epochs=12, episodes=400, batch_size=25))
    tr = make_train(cfg, real_table)
    _, m = tr.train(jax.random.PRNGKey(0), jnp.float32(0.25))
    acc, rew = np.asarray(m["accuracy"]), np.asarray(m["reward"])
    assert np.all(np.isfinite(np.asarray(m["loss"])))
    # each epoch's figure is over 400 episodes (std of an accuracy estimate ~0.02)
    assert acc[-3:].mean() > acc[0] + 0.05, acc
    assert rew[-3:].mean() > rew[0] + 0.08, rew


@pytest.mark.parametrize("trunk_grad", [False, True])
def test_policy_gradient_reaches_the_trunk_only_when_asked(fixture_table, trunk_grad):
    """Default: REINFORCE trains the decision and glance heads only; the embedding, g0 and the sequence
    model get the classifier's gradient (late-training collapses of the classifier, docs/method.md)."""
    cfg = EnvConfig(n_max=4)
    model = model_for_table(ModelConfig(), fixture_table)
    params = init_params(model, jax.random.PRNGKey(0))
    env_params = E.make_params(cfg)

    def policy_loss(p):
        traj = rollout(model, p, jax.random.PRNGKey(1), env_params, fixture_table, 32, cfg.horizon,
                       detach_policy=not trunk_grad)
        return losses(traj, 1.0, 0.0, 0.0)[1]["policy_loss"]
    g = jax.grad(policy_loss)(params)
    trunk = sum(float(jnp.abs(x).sum()) for k in ("embedding", "sequence", "g0") for x in jax.tree.leaves(g[k]))
    heads = sum(float(jnp.abs(x).sum()) for k in ("decision_head", "glance_head") for x in jax.tree.leaves(g[k]))
    assert heads > 0
    assert (trunk > 0) == trunk_grad


def test_learning_rates_decay_to_lr_final():
    from hapticjax.train import make_optimizer
    cfg = Config(train=TrainConfig(epochs=2, episodes=40, batch_size=20, lr=1e-2, sigma_lr=1e-2, lr_final=0.1,
                                   max_grad_norm=1e9))
    tx = make_optimizer(cfg)
    params = {"w": jnp.zeros(()), "log_sigma": jnp.zeros(())}
    state = tx.init(params)
    steps = []
    for _ in range(cfg.train.epochs * cfg.train.updates_per_epoch + 1):
        upd, state = tx.update({"w": jnp.ones(()), "log_sigma": jnp.ones(())}, state, params)
        steps.append(-float(upd["w"]))
    # Adam on a constant gradient moves by lr each step: the cosine from 1e-2 down to 1e-3
    assert steps[0] == pytest.approx(1e-2, rel=1e-3) and steps[-1] == pytest.approx(1e-3, rel=1e-3)
    assert all(a >= b for a, b in zip(steps, steps[1:]))


@pytest.mark.parametrize("state_sigma", [False, True])
@pytest.mark.parametrize("rollout_kind", ["episodes", "stream"])
def test_glance_entropy_bonus_pushes_ln_sigma_by_the_glance_count(fixture_table, rollout_kind, state_sigma):
    """The bonus adds exactly -coef * (executed glances per episode) to d loss / d ln sigma_i (same key,
    same rollout) and reaches nothing but sigma's parameters; with `state_sigma` sigma differs between
    states and the bonus also trains the sigma head."""
    from hapticjax import stream
    cfg = EnvConfig(n_max=4)
    model = model_for_table(ModelConfig(state_sigma=state_sigma), fixture_table)
    params = init_params(model, jax.random.PRNGKey(0))
    env_params = E.make_params(cfg)

    def loss(p, coef):
        if rollout_kind == "stream":
            traj = stream.rollout(model, p, jax.random.PRNGKey(1), env_params, fixture_table, 16, 20, cfg.horizon,
                                  detach_policy=True)
            total, parts = stream.losses(traj, 1.0, 0.5, 1.0, 0.0, 0.0, coef)
            n = jnp.maximum(traj.b_include.sum(), 1)
            glances = (traj.b_include.sum() + jnp.sum(traj.a_include & ~traj.a_stop)) / n
            sigmas = traj.a_glance_sigma
        else:
            traj = rollout(model, p, jax.random.PRNGKey(1), env_params, fixture_table, 32, cfg.horizon,
                           detach_policy=True)      # training's default: the trunk is the classifier's
            total, parts = losses(traj, 1.0, 0.5, 1.0, 0.0, 0.0, coef)
            glances = jnp.sum(traj.live & ~traj.stopped) / traj.live.shape[1]
            sigmas = traj.glance_sigma
        return total, (glances, sigmas, parts["glance_sigma"])
    (_, (glances, sigmas, mean_sigma)), g0 = jax.value_and_grad(loss, has_aux=True)(params, 0.0)
    _, g1 = jax.value_and_grad(loss, has_aux=True)(params, 0.5)
    assert float(glances) >= 1.0
    np.testing.assert_allclose(np.asarray(g1["log_sigma"] - g0["log_sigma"]), -0.5 * float(glances), rtol=1e-4)
    sigma_params = {"log_sigma", "sigma_head"}
    assert ("sigma_head" in params) == state_sigma
    for k in g0:
        same = all(np.array_equal(np.asarray(a), np.asarray(b))
                   for a, b in zip(jax.tree.leaves(g0[k]), jax.tree.leaves(g1[k])))
        assert same == (k not in sigma_params), k
    spread = float(jnp.max(sigmas) - jnp.min(sigmas))
    assert (spread > 1e-4) == state_sigma, spread
    assert 0.4 < float(mean_sigma) < 0.6     # starts near exp(init_log_sigma) = 0.497


def _untrained(table):
    """(env config, model, untrained params, env params) of the skip tests: N_max 10, so a batch of 6
    untrained episodes finishes well before the horizon."""
    cfg = EnvConfig(n_max=10)
    model = model_for_table(ModelConfig(), table)
    return cfg, model, init_params(model, jax.random.PRNGKey(0)), E.make_params(cfg)


@pytest.mark.parametrize("deterministic", [False, True])
def test_skipping_finished_decision_points_changes_no_live_step(fixture_table, deterministic):
    """The rollout skips the decision points after its whole batch has classified (a cond per step);
    every live step is that of the rollout that computes every point."""
    cfg, model, params, env_params = _untrained(fixture_table)
    roll = lambda skip: jax.jit(lambda p, k, t: rollout(model, p, k, env_params, t, 6, cfg.horizon,
                                                        deterministic=deterministic, skip_finished=skip))
    key = jax.random.PRNGKey(2)
    a, b = roll(True)(params, key, fixture_table), roll(False)(params, key, fixture_table)
    live = np.asarray(b.live)
    assert not live[-3:].any()          # the batch finished early: there were points to skip
    np.testing.assert_array_equal(np.asarray(a.live), live)
    for f in ("stopped", "decision", "glance", "reward", "log_prob", "value", "cls_ce", "correct",
              "decision_entropy", "glance_barrier"):
        np.testing.assert_allclose(np.asarray(getattr(a, f))[live], np.asarray(getattr(b, f))[live],
                                   rtol=1e-6, atol=1e-7, err_msg=f)


def test_skipping_finished_decision_points_keeps_losses_and_gradient_under_the_seed_vmap(fixture_table):
    """The losses and their gradient with the skip equal those of the rollout that computes every point,
    under the seeds vmap (where the predicate is reduced over the named axis)."""
    cfg, model, params, env_params = _untrained(fixture_table)

    def loss(p, k, skip_finished):
        traj = rollout(model, p, k, env_params, fixture_table, 6, cfg.horizon, skip_finished=skip_finished)
        return losses(traj, 1.0, 0.5, 1.0, 0.01, 0.02, adv_norm=True)[0]
    keys = jax.random.split(jax.random.PRNGKey(3), 2)
    stacked = jax.tree.map(lambda x: jnp.stack([x, x * 0.9]), params)
    grads = [jax.jit(vmap_seeds(jax.value_and_grad(functools.partial(loss, skip_finished=s)), (0, 0)))(stacked, keys)
             for s in (True, False)]
    for x, y in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1])):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-7)


def test_the_skipping_rollout_traces_the_model_step_once(fixture_table, monkeypatch):
    """The scan body traces its step once (its jaxpr is the cond's live branch, its output shapes the
    dead branch's zeros) and the last forced decision once: two env steps traced per rollout, where an
    eval_shape beside the cond made three (a tiny epoch's trace: 1.25 -> 1.07 s)."""
    cfg, model, params, env_params = _untrained(fixture_table)
    traced = []
    step = E.step
    monkeypatch.setattr(E, "step", lambda *a: traced.append(1) or step(*a))
    jax.make_jaxpr(lambda p, k: rollout(model, p, k, env_params, fixture_table, 6, cfg.horizon).reward)(
        params, jax.random.PRNGKey(0))
    assert len(traced) == 2


def test_an_evaluation_of_as_many_episodes_is_one_program(fixture_table):
    """run._programs: the final evaluation is the per-epoch evaluation's program when both run as many
    episodes (traced and compiled once), its own program otherwise."""
    from hapticjax import run
    same = dataclasses.replace(SMALL, train=dataclasses.replace(SMALL.train, eval_episodes=3, final_eval_episodes=3))
    _, _, _, ev, final = run._programs(same, fixture_table, False)
    assert final is ev
    other = dataclasses.replace(same, train=dataclasses.replace(same.train, final_eval_episodes=4))
    _, _, _, ev, final = run._programs(other, fixture_table, False)
    assert final is not ev


def test_the_runs_seed_vmap_keeps_the_skip_a_branch(fixture_table):
    """run.py's vmapped epoch reduces "any episode running" over the seed axis, so the compiled program
    branches (stablehlo.case) instead of computing both sides and selecting; an anonymous vmap selects."""
    from hapticjax import run
    cfg = dataclasses.replace(SMALL, seeds=2)
    tr, _, epoch_jit, _, _ = run._programs(cfg, fixture_table, False)
    state, _ = tr.init(jax.random.PRNGKey(0))
    states = jax.tree.map(lambda x: jnp.stack([x, x]), state)
    keys = jax.random.split(jax.random.PRNGKey(1), 2)
    assert "stablehlo.case" in epoch_jit.lower(states, keys, jnp.float32(0.25), fixture_table).as_text()
    anonymous = jax.jit(jax.vmap(tr.epoch_fn, in_axes=(0, 0, None, None)))
    assert "stablehlo.case" not in anonymous.lower(states, keys, jnp.float32(0.25), fixture_table).as_text()
