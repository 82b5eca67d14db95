"""The robustness mechanisms (issue: the optimum on every seed and setting): the mixture glance policy,
its component log-barrier, the b curriculum, presets and the random object-set generator."""

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import cli_in_process

from hapticjax import optimal
from hapticjax import policy as P
from hapticjax.config import PRESETS, Config, ConfigError, EnvConfig, ModelConfig, PretrainConfig, TrainConfig, make_config
from hapticjax.networks import grid_anchors, init_params, model_for_table
from hapticjax.world.objects import ObjectSetError, load_object_set, random_composite_set


@pytest.fixture(scope="module")
def epoch_program(fixture_table):
    """(trainer, jitted epoch_fn) of a config on the fixture table, made once per config in this module:
    the tests below run several epochs of one config (a new jax.jit of the same function traces and
    lowers it again, ~3-4 s on the 2-core CPU)."""
    from hapticjax.train import make_train

    made = {}

    def get(config):
        if config not in made:
            tr = make_train(config, fixture_table)
            made[config] = (tr, jax.jit(tr.epoch_fn))
        return made[config]

    return get


def mixture(m=3, d=2, seed=0, lead=()):
    rng = np.random.default_rng(seed)
    return P.HybridDist(jnp.asarray(rng.normal(size=lead + (2,)), jnp.float32),
                        jnp.asarray(np.tanh(rng.normal(size=lead + (m, d))), jnp.float32),
                        jnp.asarray(rng.normal(size=lead + (d,)) * 0.3 - 1.0, jnp.float32),
                        jnp.asarray(rng.normal(size=lead + (m,)), jnp.float32))


def test_mixture_log_prob_is_the_exact_density_written_out():
    dist = mixture()
    logits, means, ls, w = (np.asarray(x, np.float64) for x in (dist.component_logits, dist.mean, dist.log_sigma,
                                                                 dist.component_logits))
    pw = np.exp(w - np.log(np.exp(w).sum()))
    for glance in np.random.default_rng(1).normal(size=(6, 2)):
        dens = sum(pw[m] * np.prod([math.exp(-0.5 * ((glance[i] - means[m, i]) / math.exp(ls[i])) ** 2)
                                    / (math.exp(ls[i]) * math.sqrt(2 * math.pi)) for i in range(2)])
                   for m in range(3))
        got = float(P.glance_log_prob(dist, jnp.asarray(glance, jnp.float32)))
        assert got == pytest.approx(math.log(dens), rel=1e-5, abs=1e-5)
        # Eq. 4 and its masks are unchanged: GLANCE adds the glance term, STOP does not
        lp = float(P.log_prob(dist, jnp.int32(P.GLANCE), jnp.asarray(glance, jnp.float32), decision_forced=True))
        assert lp == pytest.approx(got, rel=1e-5, abs=1e-5)
        assert float(P.log_prob(dist, jnp.int32(P.STOP), jnp.asarray(glance, jnp.float32), True)) == 0.0


def test_mixture_samples_follow_the_density_they_are_scored_with():
    """What is executed is drawn from the density log_prob scores: component shares and spreads."""
    n = 60000
    means = jnp.array([[-0.6, -0.6], [0.6, 0.6], [0.6, -0.6]])
    w = jnp.log(jnp.array([0.5, 0.3, 0.2]))
    dist = P.HybridDist(jnp.zeros((n, 2)), jnp.broadcast_to(means, (n, 3, 2)),
                        jnp.full((n, 2), jnp.log(0.05)), jnp.broadcast_to(w, (n, 3)))
    _, g = P.sample(jax.random.PRNGKey(0), dist)
    nearest = np.argmin(((np.asarray(g)[:, None, :] - np.asarray(means)[None]) ** 2).sum(-1), axis=1)
    np.testing.assert_allclose(np.bincount(nearest, minlength=3) / n, [0.5, 0.3, 0.2], atol=0.01)
    np.testing.assert_allclose(np.std(np.asarray(g)[nearest == 0], axis=0), [0.05, 0.05], rtol=0.05)
    # the mode is the most probable component's mean, not the mixture's mean
    _, m = P.mode(dist)
    np.testing.assert_allclose(m[0], [-0.6, -0.6])


def test_single_gaussian_path_unchanged_by_the_mixture_code():
    """Without components, sampling draws exactly what it drew before the mixture existed."""
    dist = P.HybridDist(jnp.array([0.1, 0.2]), jnp.array([0.3, -0.1]), jnp.array([-0.5, -0.9]))
    key = jax.random.PRNGKey(3)
    k_d, k_g = jax.random.split(key)
    d, g = P.sample(key, dist)
    assert int(d) == int(jax.random.categorical(k_d, dist.decision_logits))
    np.testing.assert_allclose(g, dist.mean + jnp.exp(dist.log_sigma) * jax.random.normal(k_g, (2,)), rtol=1e-6)
    assert float(P.component_log_barrier(dist)) == 0.0


def test_component_barrier_gradient_does_not_vanish():
    """d/d logit_m of mean log softmax = 1/M - p_m: still ~1/M for a component of probability ~0."""
    dist = mixture(m=4)
    logits = jnp.array([8.0, 0.0, -3.0, -9.0])
    g = jax.grad(lambda l: P.component_log_barrier(dist.replace(component_logits=l)))(logits)
    p = jax.nn.softmax(logits)
    np.testing.assert_allclose(g, 0.25 - p, atol=1e-6)
    assert float(g[3]) > 0.24


def test_mixture_heads_start_on_the_grid_and_near_uniform(fixture_table):
    model = model_for_table(ModelConfig(glance_grid=3), fixture_table)
    params = init_params(model, jax.random.PRNGKey(0))
    carry, h = model.apply({"params": params}, (5,), 4, method=model.begin)
    heads = model.apply({"params": params}, h, method=model.heads)
    assert heads.glance_mean.shape == (5, 9, 2) and heads.glance_logits.shape == (5, 9)
    np.testing.assert_allclose(heads.glance_mean[0], grid_anchors(3, 2), atol=0.1)
    assert np.ptp(np.asarray(jax.nn.softmax(heads.glance_logits[0]))) < 0.05
    np.testing.assert_allclose(np.unique(grid_anchors(3, 2)[:, 0]), [-2 / 3, 0.0, 2 / 3], atol=1e-12)


def test_mixture_trains_in_both_rollouts(fixture_table):
    """One epoch per rollout runs, is finite, and the barrier bonus is reported (<= log 1/M)."""
    from hapticjax.train import make_train

    for rollout in ("episodes", "stream"):
        cfg = make_config(grid=7, epochs=1, episodes=20, batch_size=10, pretrain_sequences=4, pretrain_epochs=0,
                          glance_grid=2, glance_barrier_coef=0.05, rollout=rollout)
        tr = make_train(cfg, fixture_table)
        state, _ = tr.init(jax.random.PRNGKey(0))
        _, m = tr.epoch(state, jax.random.PRNGKey(1), jnp.float32(0.25))
        assert bool(m["loss_finite"])
        assert float(m["glance_barrier"]) < 0 and m["glance_barrier"] >= -40


def test_b_curriculum_schedule():
    from hapticjax.train import b_at

    tc = TrainConfig(epochs=200, b_start=0.25, b_ramp=0.5)
    assert float(b_at(tc, jnp.float32(0.95), 0)) == pytest.approx(0.25)
    assert float(b_at(tc, jnp.float32(0.95), 50)) == pytest.approx(0.6)
    assert float(b_at(tc, jnp.float32(0.95), 100)) == pytest.approx(0.95)      # the target by the stated epoch
    assert float(b_at(tc, jnp.float32(0.95), 199)) == pytest.approx(0.95)
    assert float(b_at(tc, jnp.float32(0.1), 0)) == pytest.approx(0.1)          # a b below b_start: as it is
    np.testing.assert_allclose(b_at(tc, jnp.array([0.1, 0.5]), 25), [0.1, 0.3125])   # vmapped b rows
    assert b_at(TrainConfig(b_start=0.0), 0.7, 3) == 0.7                        # 0: no curriculum


def test_b_curriculum_reaches_the_epoch_through_run_training(tmp_path, fixture_table):
    """A run at b = 0.75 with b_start = 0.05 trains its first epoch exactly as a run at b = 0.05 does.
    b is an argument of the programs and b_at runs on the host, so the three runs share one set of
    jitted programs (run._programs): at b = b_start the ramp is a constant b, and a b below b_start
    trains at its own b from the start (b = 0.01: it shows that b reaches the reward)."""
    from hapticjax import run as R

    base = dict(grid=7, epochs=2, episodes=20, batch_size=10, pretrain_sequences=4, pretrain_epochs=0,
                b_start=0.05, b_ramp=1.0)
    few = lambda c: dataclasses.replace(c, train=dataclasses.replace(c.train, eval_episodes=2, final_eval_episodes=2))
    lines = {}
    for name, kw in (("curriculum", dict(b=0.75)), ("low", dict(b=0.05)), ("lower", dict(b=0.01))):
        R.run_training(few(make_config(**base, **kw)), tmp_path / name, progress=False, table=fixture_table)
        lines[name] = [json.loads(l) for l in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]
    first = lambda n: lines[n][0]["train"]
    assert first("curriculum")["reward"] == pytest.approx(first("low")["reward"], abs=1e-6)
    assert first("curriculum")["reward"] != pytest.approx(first("lower")["reward"], abs=1e-6)


def test_decision_regularizers_shrink_with_b_below_reg_b_ref(fixture_table, epoch_program):
    """reg_b_ref: an epoch at b = 0.05 with reg_b_ref 0.25 is an epoch with the entropy and barrier
    coefficients times 0.2; at b >= reg_b_ref it is an epoch without it (equal up to float rounding: the
    coefficients become traced values, so XLA may order the products differently)."""
    from hapticjax.train import TrainState, decision_reg_scale

    tc = TrainConfig(reg_b_ref=0.25)
    assert float(decision_reg_scale(tc, 0.05)) == pytest.approx(0.2)
    assert float(decision_reg_scale(tc, 0.25)) == 1.0 and float(decision_reg_scale(tc, 0.9)) == 1.0
    np.testing.assert_allclose(decision_reg_scale(tc, jnp.array([0.1, 0.5])), [0.4, 1.0])   # vmapped b rows
    assert decision_reg_scale(TrainConfig(), 0.05) == 1.0                                   # 0 (default): off

    base = dict(grid=7, episodes=10, batch_size=10, pretrain_sequences=4, pretrain_epochs=0, glance_grid=0,
                entropy_coef=0.05, barrier_coef=0.05)

    def epoch(b, **kw):
        tr, epoch_fn = epoch_program(make_config(**{**base, **kw}))
        params, _ = tr.fresh_params_fn(jax.random.PRNGKey(0), fixture_table)
        state = TrainState(params=params, opt_state=tr.tx.init(params))
        out, _ = epoch_fn(state, jax.random.PRNGKey(1), jnp.float32(b), fixture_table)
        return jax.tree.leaves(out.params)

    def same(a, b):
        return all(np.allclose(x, y, rtol=1e-5, atol=1e-7) for x, y in zip(a, b))

    scaled = epoch(0.05, reg_b_ref=0.25)
    assert same(scaled, epoch(0.05, entropy_coef=0.01, barrier_coef=0.01))
    assert not same(scaled, epoch(0.05))                       # the scaling changes the update
    assert same(epoch(0.5, reg_b_ref=0.25), epoch(0.5))        # at b >= reg_b_ref: unchanged


def test_bonus_anneal_decays_every_bonus_on_the_update_count(fixture_table, epoch_program):
    """reg_final: the bonus factor follows the cosine from 1 to reg_final over the run's updates, read
    from the optimizer's step count (so a resumed run continues it); an epoch late in the run with
    reg_final 0 trains as an epoch without any bonus, and reg_final 1 (the default) changes nothing."""
    from hapticjax.train import TrainState, bonus_anneal, update_count

    tc = TrainConfig(epochs=10, episodes=100, batch_size=25, reg_final=0.2)     # 40 updates
    assert float(bonus_anneal(tc, 0)) == pytest.approx(1.0)
    assert float(bonus_anneal(tc, 20)) == pytest.approx(0.6)
    assert float(bonus_anneal(tc, 40)) == pytest.approx(0.2) and float(bonus_anneal(tc, 400)) == pytest.approx(0.2)
    assert bonus_anneal(TrainConfig(), 123) == 1.0

    base = dict(grid=7, epochs=2, episodes=10, batch_size=10, pretrain_sequences=4, pretrain_epochs=0,
                glance_grid=2, entropy_coef=0.05, barrier_coef=0.05, glance_barrier_coef=0.05,
                glance_entropy_coef=0.05)

    def late_epoch(**kw):
        """One epoch from untrained parameters whose optimizer already counts the whole run's updates."""
        tr, epoch_fn = epoch_program(make_config(**{**base, **kw}))
        params, _ = tr.fresh_params_fn(jax.random.PRNGKey(0), fixture_table)
        opt = tr.tx.init(params)
        opt = jax.tree_util.tree_map_with_path(
            lambda path, x: jnp.full_like(x, 2) if "count" in jax.tree_util.keystr(path) else x, opt)
        assert int(update_count(opt)) == 2
        out, _ = epoch_fn(TrainState(params=params, opt_state=opt), jax.random.PRNGKey(1), jnp.float32(0.5),
                          fixture_table)
        return jax.tree.leaves(out.params)

    def same(a, b):
        return all(np.allclose(x, y, rtol=1e-5, atol=1e-7) for x, y in zip(a, b))

    no_bonus = late_epoch(entropy_coef=0.0, barrier_coef=0.0, glance_barrier_coef=0.0, glance_entropy_coef=0.0)
    annealed = late_epoch(reg_final=0.0)
    assert same(annealed, no_bonus)
    assert not same(late_epoch(), no_bonus)                  # the bonuses matter in this epoch
    assert TrainConfig().reg_final == 1.0                     # the default: bonus_anneal 1 throughout (above)


def test_sigma_final_caps_the_glance_std_on_the_update_count(fixture_table, epoch_program):
    """sigma_final: the cap falls on the cosine (in ln sigma) from the initial sigma to sigma_final over
    the run's updates; an epoch at the end of the run leaves the glance std at the cap (the projection
    follows the update), one half way at the cosine's middle; 0 (the default) caps nothing (and not
    with state_sigma); a cap outside (sigma_min, initial sigma) is refused."""
    from hapticjax.train import TrainState, sigma_cap

    config = make_config(epochs=10, episodes=100, batch_size=25, sigma_final=0.05)   # 40 updates
    s0 = math.exp(config.model.init_log_sigma)
    assert float(sigma_cap(config, 0)) == pytest.approx(s0, rel=1e-5)
    assert float(sigma_cap(config, 20)) == pytest.approx(math.sqrt(0.05 * s0), rel=1e-5)
    assert float(sigma_cap(config, 40)) == pytest.approx(0.05, rel=1e-5)
    assert float(sigma_cap(config, 400)) == pytest.approx(0.05, rel=1e-5)
    for bad in (dict(sigma_final=0.6), dict(sigma_final=0.05, sigma_min=0.1), dict(sigma_final=-1.0),
                dict(sigma_final=0.05, state_sigma=True)):
        with pytest.raises(ConfigError, match="sigma_final"):
            make_config(**bad)

    base = dict(grid=7, epochs=2, episodes=10, batch_size=10, pretrain_sequences=4, pretrain_epochs=0)

    def epoch_sigma(count, **kw):
        tr, epoch_fn = epoch_program(make_config(**{**base, **kw}))
        params, _ = tr.fresh_params_fn(jax.random.PRNGKey(0), fixture_table)
        opt = jax.tree_util.tree_map_with_path(
            lambda path, x: jnp.full_like(x, count) if "count" in jax.tree_util.keystr(path) else x,
            tr.tx.init(params))
        out, m = epoch_fn(TrainState(params=params, opt_state=opt), jax.random.PRNGKey(1), jnp.float32(0.25),
                          fixture_table)
        return np.exp(np.asarray(out.params["log_sigma"])), float(m["sigma"])

    capped, metric = epoch_sigma(2, sigma_final=0.1)      # 2 updates in all: the run's end
    np.testing.assert_allclose(capped, 0.1, rtol=1e-5)
    assert metric == pytest.approx(0.1, rel=1e-5)
    free, _ = epoch_sigma(2)
    assert np.all(free > 0.3)                             # one update's step from the initial 0.497
    early, _ = epoch_sigma(0, sigma_final=0.1)            # after update 1 of 2: half way down the cosine
    np.testing.assert_allclose(early, math.sqrt(0.1 * s0), rtol=1e-5)
    floored, _ = epoch_sigma(2, sigma_final=0.1, sigma_min=0.05)   # ln(sigma - sigma_min) is capped
    np.testing.assert_allclose(floored, 0.05, rtol=1e-5)  # the parameter's exp: sigma - sigma_min


def test_mixture_temperature_default_is_on_where_the_object_is_shifted(tmp_path):
    """mixture_temp_final's default: MESH_MIXTURE_TEMP where the env shifts the object at random (a mesh
    set's default) and the glance is a mixture, else 1; a value given stays; a saved config that lacks
    the field (written before it) and the paper preset get 1."""
    from hapticjax.config import MESH_MIXTURE_TEMP  # noqa: PLC0415
    from conftest import YCB_PAIR  # noqa: PLC0415

    assert MESH_MIXTURE_TEMP == 0.1
    assert make_config().train.mixture_temp_final == 1.0                     # composite: no shift
    mesh = make_config(objects=YCB_PAIR, grid=4)
    assert mesh.env.random_shift and mesh.train.mixture_temp_final == MESH_MIXTURE_TEMP
    assert make_config(objects=YCB_PAIR, grid=4, random_shift=False).train.mixture_temp_final == 1.0
    assert make_config(objects=YCB_PAIR, grid=4, glance_grid=0).train.mixture_temp_final == 1.0
    assert make_config(objects=YCB_PAIR, grid=4, mixture_temp_final=1.0).train.mixture_temp_final == 1.0
    assert make_config(mixture_temp_final=0.5).train.mixture_temp_final == 0.5
    assert make_config("paper", objects=YCB_PAIR, grid=4).train.mixture_temp_final == 1.0
    old = mesh.to_dict()
    del old["train"]["mixture_temp_final"]
    assert Config.from_dict(old).train.mixture_temp_final == 1.0             # what that run trained with
    assert Config.from_dict(mesh.to_dict()) == mesh                          # config.json holds the value
    assert TrainConfig().mixture_temp_final is None and Config().train.mixture_temp_final == 1.0
    # a mesh run made before the default: resuming it, or collecting it, says what changed
    from experiments.rundirs import complete_run  # noqa: PLC0415
    from experiments.script import ExperimentError  # noqa: PLC0415
    from hapticjax import run as R  # noqa: PLC0415
    before = make_config(objects=YCB_PAIR, grid=4, mixture_temp_final=1.0)
    before.save(tmp_path / "config.json")
    with pytest.raises(R.RunDirError, match=r"mixture_temp_final.*pass --mixture-temp-final 1 for a run made before"):
        R._check_out_dir(mesh, tmp_path, resume=True)
    with pytest.raises(ExperimentError, match="pass --mixture-temp-final 1 for a run made before"):
        complete_run(mesh, tmp_path)
    R._check_out_dir(before, tmp_path, resume=True)                           # the old options: accepted
    with pytest.raises(R.RunDirError) as e:                                   # another difference: no hint
        R._check_out_dir(dataclasses.replace(before, seeds=2), tmp_path, resume=True)
    assert "--mixture-temp-final" not in str(e.value)
    from hapticjax.config import changed_default_hint  # noqa: PLC0415 - the sweep's refusal calls it on its dicts
    assert "pass --mixture-temp-final 1" in changed_default_hint(before.to_dict(), mesh.to_dict())
    assert changed_default_hint(before.to_dict(), before.to_dict()) == "" == changed_default_hint({}, {})


def test_mixture_temperature_anneals_the_component_choice_of_training(fixture_table):
    """mixture_temp_final: training's component temperature falls on the cosine (in ln T) from 1 to the
    final value; the distribution divides the component logits by it (so a cold one samples the most
    probable component, the deterministic policy's); an epoch late in the run trains differently from
    one at T = 1, and 1 (the default) changes nothing; it needs a mixture."""
    from hapticjax.networks import Heads
    from hapticjax.train import TrainState, make_train, mixture_temperature, update_count

    tc = TrainConfig(epochs=10, episodes=100, batch_size=25, mixture_temp_final=0.01)   # 40 updates
    assert float(mixture_temperature(tc, 0)) == pytest.approx(1.0)
    assert float(mixture_temperature(tc, 20)) == pytest.approx(0.1, rel=1e-5)
    assert float(mixture_temperature(tc, 40)) == pytest.approx(0.01, rel=1e-5)
    assert mixture_temperature(TrainConfig(), 7) is None
    with pytest.raises(ConfigError, match="needs a mixture"):
        make_config(glance_grid=0, mixture_temp_final=0.5)
    with pytest.raises(ConfigError, match="mixture_temp_final"):
        make_config(mixture_temp_final=0.0)

    d = mixture(m=4, lead=(3,))
    heads = Heads(cls_logits=None, decision_logits=d.decision_logits, glance_mean=d.mean, value=None,
                  glance_log_sigma=d.log_sigma, glance_logits=d.component_logits)
    cold = P.HybridDist.from_heads(heads, jnp.float32(1e-3))
    np.testing.assert_allclose(cold.component_logits, d.component_logits / 1e-3, rtol=1e-6)
    assert P.HybridDist.from_heads(heads).component_logits is d.component_logits
    picks = jax.vmap(lambda k: jax.random.categorical(k, cold.component_logits))(jax.random.split(jax.random.PRNGKey(0), 50))
    assert np.all(np.asarray(picks) == np.asarray(jnp.argmax(d.component_logits, -1))[None])

    base = dict(grid=7, epochs=2, episodes=10, batch_size=10, pretrain_sequences=4, pretrain_epochs=0, glance_grid=2)

    def late_epoch(**kw):
        tr = make_train(make_config(**{**base, **kw}), fixture_table)
        params, _ = tr.fresh_params_fn(jax.random.PRNGKey(0), fixture_table)
        opt = jax.tree_util.tree_map_with_path(
            lambda path, x: jnp.full_like(x, 2) if "count" in jax.tree_util.keystr(path) else x, tr.tx.init(params))
        assert int(update_count(opt)) == 2
        out, _ = jax.jit(tr.epoch_fn)(TrainState(params=params, opt_state=opt), jax.random.PRNGKey(1),
                                      jnp.float32(0.25), fixture_table)
        return jax.tree.leaves(out.params)

    same = lambda a, b: all(np.allclose(x, y, rtol=1e-5, atol=1e-7) for x, y in zip(a, b))
    assert not same(late_epoch(mixture_temp_final=0.01), late_epoch())

    # the rollout: the temperature changes the log-probabilities taken, not the component log-barrier
    # (on the model's own distribution; at t = 0 every episode is in the same state)
    from hapticjax import env as env_lib
    from hapticjax.train import rollout
    config = make_config(**base)
    tr = make_train(config, fixture_table)
    params, _ = tr.fresh_params_fn(jax.random.PRNGKey(0), fixture_table)
    run = jax.jit(lambda T: rollout(tr.model, params, jax.random.PRNGKey(2), env_lib.make_params(config.env, 0.25),
                                    fixture_table, 8, config.env.horizon, mixture_temperature=T))
    untempered = jax.jit(lambda: rollout(tr.model, params, jax.random.PRNGKey(2), env_lib.make_params(config.env, 0.25),
                                         fixture_table, 8, config.env.horizon))()
    warm, cold = run(jnp.float32(1.0)), run(jnp.float32(0.05))
    for a, b in zip(jax.tree.leaves(warm), jax.tree.leaves(untempered)):   # T = 1 is the model's own
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(cold.glance_barrier[0], warm.glance_barrier[0], rtol=1e-5)
    # the first step's log-probability is the tempered distribution's, of the action it drew
    from hapticjax.networks import HapticModel
    _, h0 = tr.model.apply({"params": params}, (8,), config.env.horizon + 1, method=HapticModel.begin)
    heads = tr.model.apply({"params": params}, h0, method=HapticModel.heads)
    want = P.log_prob(P.HybridDist.from_heads(heads, jnp.float32(0.05)), cold.decision[0], cold.glance[0], cold.forced[0])
    np.testing.assert_allclose(cold.log_prob[0], want, rtol=1e-4, atol=1e-5)
    wrong = P.log_prob(P.HybridDist.from_heads(heads), cold.decision[0], cold.glance[0], cold.forced[0])
    assert not np.allclose(cold.log_prob[0], wrong, rtol=1e-3)


def test_advantage_normalization_is_masked_and_changes_only_the_policy_term(fixture_table):
    """adv_norm: advantages become mean 0 / std 1 over the live steps only (padded steps do not count,
    whatever they hold); an epoch with it trains differently, stays finite, and the value and classifier
    losses it reports are those of the same rollout without it."""
    from hapticjax.policy import normalize_advantages
    from hapticjax.train import TrainState, make_train

    adv = jnp.array([[1.0, 3.0, 1e6], [5.0, 7.0, -1e6]])
    mask = jnp.array([[True, True, False], [True, True, False]])
    out = normalize_advantages(adv, mask)
    live = np.asarray(out)[np.asarray(mask)]
    assert live.mean() == pytest.approx(0.0, abs=1e-6) and live.std() == pytest.approx(1.0, rel=1e-5)
    np.testing.assert_allclose(live, (np.array([1.0, 3.0, 5.0, 7.0]) - 4.0) / np.sqrt(5.0), rtol=1e-5)
    assert np.all(np.isfinite(normalize_advantages(jnp.ones((3, 2)), jnp.ones((3, 2), bool))))

    for rollout in ("episodes", "stream"):
        base = dict(grid=7, episodes=10, batch_size=10, pretrain_sequences=4, pretrain_epochs=0, rollout=rollout,
                    min_glances=1)

        def epoch(**kw):
            tr = make_train(make_config(**{**base, **kw}), fixture_table)
            params, _ = tr.fresh_params_fn(jax.random.PRNGKey(0), fixture_table)
            state = TrainState(params=params, opt_state=tr.tx.init(params))
            return jax.jit(tr.epoch_fn)(state, jax.random.PRNGKey(1), jnp.float32(0.5), fixture_table)

        (s0, m0), (s1, m1) = epoch(adv_norm=False), epoch()   # on by default
        assert bool(m1["loss_finite"])
        assert float(m1["value_loss"]) == pytest.approx(float(m0["value_loss"]), rel=1e-5)   # same episodes
        assert float(m1["cls_loss"]) == pytest.approx(float(m0["cls_loss"]), rel=1e-5)
        assert float(m1["policy_loss"]) != pytest.approx(float(m0["policy_loss"]), rel=1e-3)
        assert not all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(s0.params), jax.tree.leaves(s1.params)))


def test_presets():
    paper = make_config(preset="paper")
    assert (paper.env.min_glances, paper.train.entropy_coef, paper.train.barrier_coef, paper.train.lr_final,
            paper.train.policy_trunk_grad, paper.model.glance_grid) == (0, 0.0, 0.0, 1.0, True, 0)
    assert make_config(preset="default") == make_config()
    assert make_config(preset="paper", barrier_coef=0.02).train.barrier_coef == 0.02   # explicit beats preset
    with pytest.raises(ConfigError, match="unknown preset 'nope'"):
        make_config(preset="nope")
    assert set(PRESETS) == {"default", "paper"}
    assert make_config().train.adv_norm and not paper.train.adv_norm


def test_adv_norm_flag_turns_the_default_off():
    """--adv-norm is the default; --no-adv-norm gives the paper's raw advantages (and both are
    accepted by every command that takes the learner's options)."""
    import argparse

    from hapticjax.cli import add_glance_exploration_args
    p = argparse.ArgumentParser()
    add_glance_exploration_args(p)
    assert p.parse_args([]).adv_norm is None
    assert p.parse_args(["--adv-norm"]).adv_norm is True
    assert p.parse_args(["--no-adv-norm"]).adv_norm is False
    assert make_config(adv_norm=p.parse_args(["--no-adv-norm"]).adv_norm).train.adv_norm is False


def test_new_fields_round_trip_and_old_configs_load_with_old_behaviour():
    cfg = make_config(glance_grid=3, glance_barrier_coef=0.03, b_start=0.2, b_ramp=0.4)
    assert Config.from_json(cfg.to_json()) == cfg
    old = json.loads(Config().to_json())
    for part, name in (("model", "glance_grid"), ("train", "glance_barrier_coef"), ("train", "b_start")):
        old[part].pop(name)
    loaded = Config.from_dict(old)
    assert (loaded.model.glance_grid, loaded.train.glance_barrier_coef, loaded.train.b_start) == (0, 0.0, 0.0)
    for bad, match in ((dict(glance_grid=-1), "glance_grid"), (dict(b_start=1.0), "b_start"),
                       (dict(b_ramp=0.0), "b_ramp"), (dict(glance_barrier_coef=-1.0), "glance_barrier_coef")):
        with pytest.raises(ConfigError, match=match):
            make_config(**bad)


def test_random_sets_are_distinct_reproducible_and_bounded():
    a = random_composite_set(16, 3)
    assert a == random_composite_set(16, 3) and a != random_composite_set(16, 4)
    assert len(set(a.features)) == 16 and all(0 <= f < 6 for t in a.features for f in t)
    b = random_composite_set(81, 0, (2, 3, 4))                  # every tuple over 3 features
    assert len(set(b.features)) == 81 and {f for t in b.features for f in t} == {2, 3, 4}
    assert len(set(random_composite_set(1296, 0).features)) == 1296
    for k in (0, 1, 1297, 2.5, True):
        with pytest.raises(ObjectSetError, match=r"2\.\.1296"):
            random_composite_set(k, 0)
    with pytest.raises(ObjectSetError, match=r"2\.\.81"):
        random_composite_set(82, 0, (2, 3, 4))
    with pytest.raises(ObjectSetError, match="features"):
        random_composite_set(5, 0, (2, 2))


def cli(*args, cwd):
    return cli_in_process(*args, cwd=cwd)


def test_objects_command_writes_a_loadable_set_and_prints_its_optimum(tmp_path):
    out = tmp_path / "set.json"
    r = cli("objects", "--random", "12", "--seed", "5", "--features", "2,3,4", "--out", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout)
    loaded = load_object_set(str(out))
    assert loaded.features == random_composite_set(12, 5, (2, 3, 4)).features
    assert info["expected_glances"] == pytest.approx(optimal.expected_glances(loaded).expected_glances)
    assert info["fixed_n_accuracy"]["2"] == pytest.approx(optimal.fixed_n_accuracy(loaded, 2))


@pytest.mark.parametrize("args, match", [
    (("objects", "--random", "0", "--out", "x.json"), "2..1296"),
    (("objects", "--random", "5", "--features", "1,1", "--out", "x.json"), "features"),
    (("objects", "--random", "5", "--out", "nodir/x.json"), "does not exist"),
    (("train", "--preset", "nope", "--out", "run"), "unknown preset"),
])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, args, match):
    r = cli(*args, cwd=tmp_path)
    assert r.returncode == 2 and match in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert list(tmp_path.iterdir()) == []
