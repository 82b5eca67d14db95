"""REINFORCE with a learned baseline on the hybrid policy (paper Sec. III-B), PureJaxRL style.

`make_train(config, table)` closes over everything static and returns pure, jitted functions:

  init(key) -> (TrainState, pretrain metrics)    fresh parameters and classifier pre-training (pretrain.py;
                                                 run.py drives the same pre-training as a host loop)
  epoch(state, key, b) -> (TrainState, metrics)  one epoch: `updates_per_epoch` sequential updates, each on
                                                 `batch_size` fresh on-policy episodes
  train(key, b) -> (TrainState, metrics[epochs]) init + all epochs in one `lax.scan`

b is traced, so `jax.vmap(train)` sweeps seeds and b at once. Epoch e always uses
`epoch_key(key, e)`, which is what makes a resumed run identical to an uninterrupted one.

One update differentiates straight through a rollout (`rollout`): a `lax.scan` over the decision
points with the sampled actions under stop_gradient, so one forward and one backward pass give the
REINFORCE term, the baseline's MSE and the classifier's cross-entropy. Steps of finished episodes
are carried along (static shapes) and masked out of every sum; once the whole batch has classified,
the remaining decision points are skipped (a `lax.cond` per step, its predicate reduced over the seed
vmap axis: `vmap_seeds`).

Losses per update, averaged over the batch's episodes (B) or live steps:
  policy  -(1/B) sum_t live_t * log pi(a_t|s_t) * (G_t - v(s_t))    with G_t = sum_k gamma^(k-t) r_k
  value   value_coef * mean over live steps of (v(s_t) - G_t)^2
  cls     cls_coef * (1/B) sum over classification steps of CE(f_c(h_t), c)
  entropy -entropy_coef * (1/B) sum over free decisions of H(pi_d(.|s_t))   (keeps STOP explored)
  barrier -barrier_coef * (1/B) sum over free decisions of mean_a log pi_d(a|s_t)   (revives STOP: its
          gradient does not vanish as pi_d(STOP) -> 0, the entropy's does; see policy.decision_log_barrier)
  glance  -glance_entropy_coef * (1/B) sum over executed glances of H(pi_g), sigma counted up to
          glance_entropy_cap (policy.glance_entropy; coef 0 by default)
  mixture -glance_barrier_coef * (1/B) sum over executed glances of mean_m log pi(m|s_t) (a mixture
          glance's component choice, policy.component_log_barrier; 0 without a mixture)

The b curriculum (TrainConfig.b_start) is `b_at(train_config, b, epoch)`: every caller of `epoch`
passes the curriculum's b of that epoch (b stays traced); evaluation always uses the target b.
With TrainConfig.reg_final < 1 the four bonus coefficients (entropy, barrier, glance, mixture) decay on
the learning rates' cosine (`bonus_anneal`, counted by the optimizer's step count). With
TrainConfig.sigma_final > 0 each update ends by holding the glance std below a cap on the same cosine
(`sigma_cap`, `cap_sigma`); with TrainConfig.mixture_temp_final < 1 the training rollouts draw a
mixture glance's component at a temperature falling on it (`mixture_temperature`).
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import optax
from jax.extend.core import jaxpr_as_fun

from hapticjax import env as env_lib
from hapticjax import policy as pol
from hapticjax import stream
from hapticjax.parallel import shard_batch
from hapticjax.config import Config
from hapticjax.networks import HapticModel, init_params, model_for_table
from hapticjax.table import GlanceTable


@flax.struct.dataclass
class TrainState:
    params: Any
    opt_state: Any


@flax.struct.dataclass
class Trajectory:
    """Per decision point, time-major [T + 1, B]."""

    live: jax.Array        # the step is a decision of an unfinished episode
    stopped: jax.Array     # this step classified
    forced: jax.Array      # the decision was forced (no log pi_d)
    decision: jax.Array
    glance: jax.Array      # [T + 1, B, d] sampled glance (unclipped)
    reward: jax.Array
    log_prob: jax.Array
    value: jax.Array
    cls_ce: jax.Array      # cross-entropy of the classifier at this step
    decision_entropy: jax.Array
    decision_barrier: jax.Array  # mean_a log pi_d(a | s_t) (policy.decision_log_barrier)
    glance_entropy: jax.Array    # H(pi_g) at this step, sigma counted up to the cap (policy.glance_entropy)
    glance_barrier: jax.Array    # mean_m log pi(m | s_t) of a mixture glance (policy.component_log_barrier)
    glance_sigma: jax.Array      # mean_i sigma_i of the glance Gaussian at this step
    correct: jax.Array     # argmax classifier right at this step
    object_index: jax.Array  # [B]
    record: Any = None     # rollout(record=True): what replay.py draws (RECORD_FIELDS), else None


class Trainer(NamedTuple):
    """Bound functions (the table is passed to the jitted code as an argument, never baked into the
    compiled program as a constant) and their unbound forms `*_fn(..., table)` for callers that jit or
    vmap around them: close over the table in an outer jit and it becomes a constant again."""

    init: Callable
    epoch: Callable
    train: Callable
    init_fn: Callable
    epoch_fn: Callable
    train_fn: Callable
    model: HapticModel
    fresh_params_fn: Callable      # (key, table) -> (params, pre-training key): init_fn's first half
    pretrainer: Any                # pretrain.Pretrainer: init_fn's second half, also as host-loop pieces
    tx: optax.GradientTransformation


def bind_table(fn: Callable, table: GlanceTable) -> Callable:
    """jit(fn) with its last argument fixed to `table`, passed at call time."""
    jitted = jax.jit(fn)
    return lambda *args: jitted(*args, table)


def b_at(tc, b, epoch):
    """The balancing factor epoch `epoch` (0-based) trains with: with a curriculum (tc.b_start > 0 and
    below b) a linear ramp from b_start to b over the first b_ramp x epochs, then b; else b. Traced in
    b and epoch, so a vmapped sweep over b keeps one program."""
    if not tc.b_start:
        return b
    ramp = jnp.clip(jnp.asarray(epoch, jnp.float32) / max(tc.b_ramp * tc.epochs, 1e-9), 0.0, 1.0)
    start = jnp.minimum(jnp.float32(tc.b_start), b)
    return start + (b - start) * ramp


def decision_reg_scale(tc, b):
    """The factor on the decision regularizers (entropy_coef, barrier_coef) at training b: min(1, b /
    tc.reg_b_ref), or 1 without it. Their pull on log pi(STOP) competes with the glance penalty 2b/N_max
    in the policy gradient; held constant, at a small b they outweigh it and keep CONTINUE likely where
    STOP is right (measured: b = 0.05 over-glanced, docs/method.md). Exactly 1 at b >= reg_b_ref."""
    if not tc.reg_b_ref:
        return 1.0
    return jnp.minimum(jnp.float32(1.0), jnp.asarray(b, jnp.float32) / jnp.float32(tc.reg_b_ref))


def bonus_anneal(tc, update):
    """The factor on every exploration bonus at the run's update `update` (0-based): the learning
    rates' cosine from 1 down to tc.reg_final over the run's updates, or exactly 1 with reg_final = 1.
    The bonuses keep the sampled policy spread out (every mixture component, STOP and CONTINUE alive);
    held to the end, the sampled policy stays noisier than the deterministic one that is evaluated, and
    at a small b an extra glance pays for that noise (measured: b = 0.05 over-glanced, docs/method.md)."""
    if tc.reg_final == 1:
        return 1.0
    return tc.reg_final + (1.0 - tc.reg_final) * _cosine(tc, update)


def _cosine(tc, update):
    """The learning rates' cosine at update `update` (0-based) of the run: 1 at the start, 0 from the
    last update on."""
    frac = jnp.clip(jnp.asarray(update, jnp.float32) / (tc.epochs * tc.updates_per_epoch), 0.0, 1.0)
    return 0.5 * (1.0 + jnp.cos(jnp.pi * frac))


def sigma_cap(config: Config, update):
    """The glance std's cap at update `update` (TrainConfig.sigma_final > 0): ln sigma falls on the
    learning rates' cosine from ModelConfig.init_log_sigma to ln sigma_final over the run's updates."""
    lo, hi = math.log(config.train.sigma_final), config.model.init_log_sigma
    return jnp.exp(lo + (hi - lo) * _cosine(config.train, update))


def mixture_temperature(tc, update):
    """The temperature training samples a mixture glance's component at (TrainConfig.mixture_temp_final
    < 1), or None (1, the model's own distribution): ln T falls on the learning rates' cosine from 0 to
    ln mixture_temp_final over the run's updates. (A TrainConfig outside a Config has None, its default
    unresolved: Config resolves it, config.MESH_MIXTURE_TEMP; read as 1 here.)"""
    if tc.mixture_temp_final in (None, 1):
        return None
    return jnp.exp(math.log(tc.mixture_temp_final) * (1.0 - _cosine(tc, update)))


def cap_sigma(config: Config, params, cap):
    """`params` with the glance std's shared parameter held at or below `cap` (it is ln sigma, or
    ln(sigma - sigma_min) with a floor): a projection after each update, so evaluation, replay and the
    next update see the capped sigma."""
    floor = config.model.sigma_min
    bound = jnp.log(cap - floor) if floor else jnp.log(cap)
    return {**params, "log_sigma": jnp.minimum(params["log_sigma"], bound)}


def update_count(opt_state) -> jax.Array:
    """The number of updates applied so far (the optimizer's own step count, so it resumes with it)."""
    return optax.tree_utils.tree_get_all_with_path(opt_state, "count")[0][1]


def epoch_key(key: jax.Array, epoch) -> jax.Array:
    return jax.random.fold_in(key, epoch)


def split_run_key(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(init + pre-training, training epochs, evaluation) streams of one seed."""
    k_init, k_train, k_eval = jax.random.split(key, 3)
    return k_init, k_train, k_eval


RECORD_FIELDS = ("cls_logits", "decision_logits", "pressure", "pose", "shift", "offset")
SEED_AXIS = "seeds"   # the axis name the seed (and sweep-row) vmaps of run.py and the experiments bind


def vmap_seeds(fn: Callable, in_axes) -> Callable:
    """jax.vmap over seeds (or sweep rows) with the axis named SEED_AXIS, so a rollout inside skips its
    finished decision points for all of them at once (`rollout`'s skip_finished)."""
    return jax.vmap(fn, in_axes=in_axes, axis_name=SEED_AXIS)


def any_over_axes(pred: jax.Array, axes: tuple[str, ...]) -> jax.Array:
    """`pred` (a scalar bool) OR-reduced over those of the named vmap axes `axes` that are bound where it
    is traced (an unbound name is skipped: outside such a vmap there is nothing to reduce over)."""
    x = pred.astype(jnp.int32)
    for name in axes:
        try:
            x = jax.lax.pmax(x, name)
        except NameError:
            pass
    return x > 0


def rollout(model: HapticModel, params, key: jax.Array, env_params: env_lib.EnvParams, table: GlanceTable,
            batch: int, horizon: int, *, deterministic: bool = False, object_index=None,
            detach_value: bool = True, detach_policy: bool = False,
            glance_entropy_cap: float | None = None, record: bool = False,
            skip_finished: bool = True, sync_axes: tuple[str, ...] = (SEED_AXIS,),
            mixture_temperature=None, sampled: tuple[str, ...] | None = None) -> Trajectory:
    """`batch` episodes of at most `horizon` glances; differentiable in params (actions are sampled under
    stop_gradient). `deterministic` takes the policy's mode; `object_index` [batch] fixes the objects.
    `record` also keeps, per decision point, the classifier and decision logits, the observation the
    step returned and where the episode put the object (the env state's cell shift and offset)
    (`Trajectory.record`, keyed by RECORD_FIELDS): what an episode picture shows, taken
    from the very rollout that evaluation runs rather than recomputed beside it. `skip_finished` (the
    default) skips the decision points after the whole batch has classified, reducing "any episode
    still running" over the named vmap axes `sync_axes` too (so vmap seeds with
    `axis_name=SEED_AXIS`); False computes every point, as a reference: the live steps are the same.
    `mixture_temperature` (training's, `mixture_temperature`): a mixture glance's component is drawn,
    and its log-probability taken, from softmax(logits / T). `sampled` (a diagnostic, overrides
    `deterministic`): only these parts of each action are sampled, the rest at their mode
    (policy.sample_parts)."""
    apply = lambda method, *a: model.apply({"params": params}, *a, method=method)
    k_reset, k_steps = jax.random.split(key)
    reset_keys = jax.random.split(k_reset, batch)
    if object_index is None:
        _, state = jax.vmap(env_lib.reset, (0, None, None))(reset_keys, env_params, table)
    else:
        _, state = jax.vmap(env_lib.reset, (0, None, None, 0))(reset_keys, env_params, table, object_index)
    carry, h = apply(HapticModel.begin, (batch,), horizon + 1)
    state, carry, h = shard_batch((state, carry, h))

    def decide(h, state, key):
        heads = apply(HapticModel.heads, h, detach_value, detach_policy)
        dist = pol.HybridDist.from_heads(heads, mixture_temperature)
        k_act, k_env = jax.random.split(key)
        if sampled is not None:
            decision, glance = pol.sample_parts(k_act, dist, sampled)
        else:
            decision, glance = pol.mode(dist) if deterministic else pol.sample(k_act, dist)
        decision, glance = jax.lax.stop_gradient((decision, glance))
        forced, forced_value = jax.vmap(env_lib.forced_decision, (0, None))(state, env_params)
        decision = jnp.where(forced, forced_value, decision)
        label = jnp.argmax(heads.cls_logits, axis=-1).astype(jnp.int32)
        action = env_lib.Action(decision=decision, glance=glance, label=label)
        env_keys = jax.random.split(k_env, batch)
        obs, new_state, reward, _, info = jax.vmap(env_lib.step, (0, 0, 0, None, None))(
            env_keys, state, action, env_params, table)
        ce = optax.softmax_cross_entropy_with_integer_labels(heads.cls_logits, state.object_index)
        out = dict(live=~state.done, stopped=info["stopped"], forced=forced, decision=decision, glance=glance,
                   reward=reward, log_prob=pol.log_prob(dist, decision, glance, forced), value=heads.value,
                   cls_ce=ce, correct=label == state.object_index, decision_entropy=pol.entropy(dist)[0],
                   decision_barrier=pol.decision_log_barrier(dist),
                   glance_entropy=pol.glance_entropy(dist, glance_entropy_cap),
                   # on the model's own component distribution: the barrier keeps the model's
                   # components alive, the temperature alone makes training's draw the most probable
                   glance_barrier=pol.component_log_barrier(pol.HybridDist.from_heads(heads)),
                   glance_sigma=jnp.exp(heads.glance_log_sigma).mean(-1))
        if record:
            out.update(cls_logits=heads.cls_logits, decision_logits=heads.decision_logits,
                       pressure=obs.pressure, pose=obs.pose, shift=state.shift, offset=state.offset)
        return obs, new_state, out

    def step(c, key_t):
        carry, h, state = c
        obs, state, out = decide(h, state, key_t)
        g = apply(HapticModel.embed, obs.pressure, obs.pose)
        carry, h = apply(HapticModel.advance, carry, g)
        return (carry, h, state), out

    def body(c, key_t):
        # Once every episode has classified, the remaining decision points are all dead (masked out of
        # every sum and statistic): skip their work, forward and backward (a trained policy's batch of 25
        # is done after ~5 of the 11). The predicate is reduced over the batch and over the named vmap
        # axes in `sync_axes` bound here, so it stays unbatched and the cond a branch (a batched
        # predicate would turn it into a select that runs both sides).
        live = any_over_axes(jnp.any(~c[2].done), sync_axes)
        # `step` traced once: its jaxpr is the live branch and its output shapes the dead branch's zeros
        # (an eval_shape beside cond traced the model's step a second time: a tiny epoch's trace 1.25 ->
        # 1.07 s without it, docs/performance.md "Tracing")
        closed, shapes = jax.make_jaxpr(step, return_shape=True)(c, key_t)
        tree = jax.tree.structure(shapes)
        live_step = lambda c, k: jax.tree.unflatten(tree, jaxpr_as_fun(closed)(*jax.tree.leaves((c, k))))
        skip = lambda c, _: (c, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes[1]))
        return jax.lax.cond(live, live_step, skip, c, key_t)

    keys = jax.random.split(k_steps, horizon + 1)
    (carry, h, state), outs = jax.lax.scan(body if skip_finished else step, (carry, h, state), keys[:-1])
    _, _, last = decide(h, state, keys[-1])  # t = horizon: forced classification, no glance to embed
    outs = jax.tree.map(lambda xs, x: jnp.concatenate([xs, x[None]], axis=0), outs, last)
    extra = {k: outs.pop(k) for k in RECORD_FIELDS} if record else None
    return Trajectory(object_index=state.object_index, record=extra, **outs)


def returns(reward: jax.Array, gamma) -> jax.Array:
    """G_t = r_t + gamma G_{t+1} along the leading (time) axis."""
    def back(g, r):
        g = r + gamma * g
        return g, g
    _, g = jax.lax.scan(back, jnp.zeros_like(reward[0]), reward, reverse=True)
    return g


def losses(traj: Trajectory, gamma, value_coef, cls_coef, entropy_coef=0.0,
           barrier_coef=0.0, glance_entropy_coef=0.0, glance_barrier_coef=0.0,
           adv_norm: bool = False) -> tuple[jax.Array, dict]:
    """The three loss terms of one batch. Every sum selects with `live` (jnp.where, not a product), so
    finished episodes' padded steps contribute nothing, not even a NaN."""
    live = traj.live
    batch = live.shape[1]
    masked = lambda x: jnp.where(live, x, 0.0)
    g = jax.lax.stop_gradient(returns(masked(traj.reward), gamma))
    # The value is masked before it is used, not only its square after: where() sends a zero cotangent
    # to a dead step, and a NaN there times that zero (the square's 2 (v - g), the advantage times
    # d log pi) would still make the gradient NaN.
    value = masked(traj.value)
    adv = g - jax.lax.stop_gradient(value)
    if adv_norm:
        adv = pol.normalize_advantages(adv, live)
    policy_loss = -jnp.sum(masked(traj.log_prob * adv)) / batch
    value_loss = jnp.sum(masked((value - g) ** 2)) / jnp.maximum(live.sum(), 1)
    cls_loss = jnp.sum(jnp.where(live & traj.stopped, traj.cls_ce, 0.0)) / batch
    free = live & ~traj.forced
    entropy = jnp.sum(jnp.where(free, traj.decision_entropy, 0.0)) / batch
    barrier = jnp.sum(jnp.where(free, traj.decision_barrier, 0.0)) / batch
    glancing = live & ~traj.stopped      # executed glances (a STOP's glance is never executed)
    glance_entropy = jnp.sum(jnp.where(glancing, traj.glance_entropy, 0.0)) / batch
    glance_barrier = jnp.sum(jnp.where(glancing, traj.glance_barrier, 0.0)) / batch
    glance_sigma = jnp.sum(jnp.where(glancing, traj.glance_sigma, 0.0)) / jnp.maximum(glancing.sum(), 1)
    return pol.total_loss(dict(policy_loss=policy_loss, value_loss=value_loss, cls_loss=cls_loss,
                               decision_entropy=entropy, decision_barrier=barrier, glance_entropy=glance_entropy,
                               glance_sigma=glance_sigma, glance_barrier=glance_barrier),
                          value_coef, cls_coef, entropy_coef, barrier_coef, glance_entropy_coef, glance_barrier_coef)


def episode_stats(traj: Trajectory) -> dict:
    """Accuracy, glances and return of the batch's episodes (every episode classifies exactly once)."""
    stopped = traj.stopped & traj.live
    glances = jnp.sum(traj.live & ~traj.stopped, axis=0)
    return dict(accuracy=jnp.mean(jnp.sum(stopped & traj.correct, axis=0)),
                glances=jnp.mean(glances), reward=jnp.mean(jnp.sum(traj.reward * traj.live, axis=0)),
                episodes=jnp.float32(traj.live.shape[1]))


def make_optimizer(config: Config) -> optax.GradientTransformation:
    """Adam with global-norm clipping; log sigma gets its own (larger) step size, as the glance spread
    must shrink from the exploration area to the socket size within the budget. Both decay on a cosine
    to `lr_final` x their value by the last update: with constant rates, runs that reached the optimum
    by epoch 50 drifted away from it after epoch 100 (gradient-norm spikes, the classifier's accuracy
    falling to 75 %; measured, docs/method.md), and Table III reports the final epoch."""
    t = config.train
    def labels(params):
        return {k: jax.tree.map(lambda _: "sigma" if k == "log_sigma" else "net", v) for k, v in params.items()}
    steps = t.epochs * t.updates_per_epoch
    sched = lambda lr: lr if t.lr_final == 1 else optax.cosine_decay_schedule(lr, steps, alpha=t.lr_final)
    return optax.chain(optax.clip_by_global_norm(t.max_grad_norm),
                       optax.multi_transform({"net": optax.adam(sched(t.lr)), "sigma": optax.adam(sched(t.sigma_lr))},
                                             labels))


def make_train(config: Config, table: GlanceTable) -> Trainer:
    """The training functions of `config` for tables shaped like `table` (see module doc)."""
    from hapticjax.pretrain import make_pretrain

    model = model_for_table(config.model, table)
    tx = make_optimizer(config)
    tc, horizon = config.train, config.env.horizon
    pretrainer = make_pretrain(config, table, model)

    def fresh_params(key, table):
        """(untrained params, the pre-training key) of one seed's init key."""
        k_params, k_pre = jax.random.split(key)
        return init_params(model, k_params, table.pressure.shape[-2:], table.pose.shape[-1]), k_pre

    def init(key, table):
        params, k_pre = fresh_params(key, table)
        params, pre_metrics = pretrainer.pretrain(k_pre, params, table)
        return TrainState(params=params, opt_state=tx.init(params)), pre_metrics

    def loss_fn(params, key, env_params, table, anneal=1.0, temperature=None):
        reg = decision_reg_scale(tc, env_params.b) * anneal
        coefs = (tc.gamma, tc.value_coef, tc.cls_coef, reg * tc.entropy_coef, reg * tc.barrier_coef,
                 anneal * tc.glance_entropy_coef, anneal * tc.glance_barrier_coef)
        if tc.rollout == "stream":
            traj = stream.rollout(model, params, key, env_params, table, tc.batch_size,
                                  tc.steps_of_stream(horizon), horizon, detach_policy=not tc.policy_trunk_grad,
                                  glance_entropy_cap=tc.glance_entropy_cap, mixture_temperature=temperature)
            total, parts = stream.losses(traj, *coefs, adv_norm=tc.adv_norm)
            return total, dict(loss=total, **parts, **stream.episode_stats(traj))
        traj = rollout(model, params, key, env_params, table, tc.batch_size, horizon,
                       detach_policy=not tc.policy_trunk_grad, glance_entropy_cap=tc.glance_entropy_cap,
                       mixture_temperature=temperature)
        total, parts = losses(traj, *coefs, adv_norm=tc.adv_norm)
        return total, dict(loss=total, **parts, **episode_stats(traj))

    def epoch(state: TrainState, key, b, table):
        env_params = env_lib.make_params(config.env, b)

        def update(s, k):
            anneal = bonus_anneal(tc, update_count(s.opt_state))
            temperature = mixture_temperature(tc, update_count(s.opt_state))
            (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(s.params, k, env_params, table, anneal,
                                                                        temperature)
            upd, opt_state = tx.update(grads, s.opt_state, s.params)
            aux["grad_norm"] = optax.tree.norm(grads)
            params = optax.apply_updates(s.params, upd)
            if tc.sigma_final:
                params = cap_sigma(config, params, sigma_cap(config, update_count(opt_state)))
            return TrainState(params, opt_state), aux

        state, aux = jax.lax.scan(update, state, jax.random.split(key, tc.updates_per_epoch))
        metrics = jax.tree.map(jnp.mean, aux)
        # Per-episode statistics weighted by each update's episode count (equal counts in episodes mode).
        w = aux["episodes"] / jnp.maximum(aux["episodes"].sum(), 1.0)
        for k in ("accuracy", "glances", "reward"):
            metrics[k] = jnp.sum(w * aux[k])
        metrics["episodes"] = aux["episodes"].sum()
        metrics["loss_finite"] = jnp.all(jnp.isfinite(aux["loss"]))
        metrics["sigma"] = jnp.exp(model.apply({"params": state.params}, method=HapticModel.log_sigma)).mean()
        return state, metrics

    def train(key, b, table):
        k_init, k_train, _ = split_run_key(key)
        state, _ = init(k_init, table)
        def one(s, e):
            return epoch(s, epoch_key(k_train, e), b_at(tc, b, e), table)
        return jax.lax.scan(one, state, jnp.arange(tc.epochs))

    return Trainer(init=bind_table(init, table), epoch=bind_table(epoch, table), train=bind_table(train, table),
                   init_fn=init, epoch_fn=epoch, train_fn=train, model=model, fresh_params_fn=fresh_params,
                   pretrainer=pretrainer, tx=tx)
