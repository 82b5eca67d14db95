"""Episode streams with auto-reset: training compute spent only on glances that happen.

The episodic rollout (`train.rollout`) scans a fixed N_max + 1 decision points for every episode, so
once the policy stops after 2-3 glances most of its embedding and sequence-model work is on finished
episodes. Here each of `slots` parallel slots runs episodes back to back for `steps` scan steps (as
PureJaxRL's auto-reset environments do), and every scan step executes exactly one glance per slot:

  A  the running episode decides on h (GLANCE or STOP, the usual forced rules);
  B  if A stopped (or at step 0), a new episode starts in the same step: its first decision is made on
     h0 (the sequence model after g0, the same for every episode) and is a forced GLANCE;
  the step's one glance (A's, or the new episode's first) is embedded and advances the slot's sequence
  model (from the reset carry where a new episode began).

This needs the first decision of every episode to be a forced GLANCE (min_glances >= 1, or fixed-N
mode), which config.py checks.

Unbiased truncation: an episode starting at step s ends by step s + horizon, so every episode with
s <= steps - 1 - horizon is complete inside the window. Exactly those episodes enter the losses and
statistics; later ones are computed but discarded. Whether an episode is included depends only on when
it starts, i.e. on earlier episodes, never on its own course, so the included episodes are an unbiased
sample of the policy's episodes (dropping the unfinished ones instead would under-sample long
episodes). The fraction discarded is at most horizon / steps.

Losses are those of `train.losses` (REINFORCE with baseline, MSE value, classifier CE, decision
entropy and log-barrier), summed over the included episodes' decisions and divided by their number.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from hapticjax import env as env_lib
from hapticjax import policy as pol
from hapticjax.networks import HapticModel
from hapticjax.parallel import shard_batch
from hapticjax.table import GlanceTable


@flax.struct.dataclass
class StreamTrajectory:
    """Per scan step, time-major [steps, slots]: decision A of the running episode, decision B of an
    episode starting in this step."""

    a_valid: jax.Array        # A exists (False at step 0, where every slot starts a new episode)
    a_include: jax.Array      # A belongs to an included episode
    a_stop: jax.Array
    a_forced: jax.Array
    a_reward: jax.Array
    a_log_prob: jax.Array
    a_value: jax.Array
    a_cls_ce: jax.Array
    a_correct: jax.Array
    a_entropy: jax.Array
    a_barrier: jax.Array
    b_begin: jax.Array        # an episode starts in this step
    b_include: jax.Array
    b_reward: jax.Array
    b_log_prob: jax.Array
    b_value: jax.Array
    a_glance_entropy: jax.Array   # H(pi_g) of A's and of B's glance Gaussian
    b_glance_entropy: jax.Array
    a_glance_sigma: jax.Array     # mean_i sigma_i of those Gaussians
    b_glance_sigma: jax.Array
    a_glance_barrier: jax.Array   # policy.component_log_barrier of A's and of B's glance
    b_glance_barrier: jax.Array


def cutoff(steps: int, horizon: int) -> int:
    """Last start step whose episodes are certain to end inside the window."""
    return steps - 1 - horizon


def rollout(model: HapticModel, params: Any, key: jax.Array, env_params: env_lib.EnvParams, table: GlanceTable,
            slots: int, steps: int, horizon: int, *, detach_value: bool = True,
            detach_policy: bool = False, glance_entropy_cap: float | None = None,
            mixture_temperature=None) -> StreamTrajectory:
    """`slots` streams of `steps` glances each; differentiable in params (actions under stop_gradient).
    `mixture_temperature`: as train.rollout's."""
    if steps <= horizon:
        raise ValueError(f"stream steps ({steps}) must exceed the horizon ({horizon})")
    apply = lambda method, *a: model.apply({"params": params}, *a, method=method)
    carry0, h0 = apply(HapticModel.begin, (slots,), horizon + 1)
    heads0 = apply(HapticModel.heads, h0, detach_value, detach_policy)
    last_start = cutoff(steps, horizon)
    vstep = jax.vmap(env_lib.step, (0, 0, 0, None, None))
    vreset = jax.vmap(env_lib.reset, (0, None, None))
    select = lambda m, new, old: jax.tree.map(
        lambda n, o: jnp.where(m.reshape(m.shape + (1,) * (n.ndim - m.ndim)), n, o), new, old)

    k0, k_steps = jax.random.split(key)
    _, state = vreset(jax.random.split(k0, slots), env_params, table)
    state, carry0, h0, heads0 = shard_batch((state, carry0, h0, heads0))
    dist0 = pol.HybridDist.from_heads(heads0, mixture_temperature)

    def body(c, xs):
        carry, h, state, start, a_valid = c
        t, k = xs
        k_a, k_stop, k_reset, k_b, k_glance = jax.random.split(k, 5)
        # A: the running episode decides.
        heads = apply(HapticModel.heads, h, detach_value, detach_policy)
        dist = pol.HybridDist.from_heads(heads, mixture_temperature)
        decision, glance_a = jax.lax.stop_gradient(pol.sample(k_a, dist))
        forced, forced_value = jax.vmap(env_lib.forced_decision, (0, None))(state, env_params)
        decision = jnp.where(forced, forced_value, decision)
        label = jnp.argmax(heads.cls_logits, axis=-1).astype(jnp.int32)
        a_stop = a_valid & (decision == env_lib.STOP)
        stop_action = env_lib.Action(decision=jnp.full_like(decision, env_lib.STOP), glance=glance_a, label=label)
        _, _, r_stop, _, _ = vstep(jax.random.split(k_stop, slots), state, stop_action, env_params, table)
        a_include = a_valid & (start <= last_start)
        ce = optax.softmax_cross_entropy_with_integer_labels(heads.cls_logits, state.object_index)
        a_correct = label == state.object_index
        # B: a new episode where A stopped (or at step 0); its first decision is a forced GLANCE on h0.
        begin = a_stop | ~a_valid
        _, fresh = vreset(jax.random.split(k_reset, slots), env_params, table)
        state = select(begin, fresh, state)
        _, glance_b = jax.lax.stop_gradient(pol.sample(k_b, dist0))
        glance = jnp.where(begin[:, None], glance_b, glance_a)
        go = env_lib.Action(decision=jnp.full_like(decision, env_lib.GLANCE), glance=glance, label=label)
        obs, state, r_glance, _, _ = vstep(jax.random.split(k_glance, slots), state, go, env_params, table)
        g = apply(HapticModel.embed, obs.pressure, obs.pose)
        carry, h = apply(HapticModel.advance, select(begin, carry0, carry), g)
        out = StreamTrajectory(
            a_valid=a_valid, a_include=a_include, a_stop=a_stop, a_forced=forced,
            a_reward=jnp.where(a_stop, r_stop, r_glance),
            a_log_prob=pol.log_prob(dist, decision, glance_a, forced),
            a_value=heads.value, a_cls_ce=ce, a_correct=a_correct,
            a_entropy=pol.entropy(dist)[0], a_barrier=pol.decision_log_barrier(dist),
            b_begin=begin, b_include=begin & (t <= last_start), b_reward=r_glance,
            b_log_prob=pol.glance_log_prob(dist0, glance_b), b_value=heads0.value,
            a_glance_entropy=pol.glance_entropy(dist, glance_entropy_cap),
            b_glance_entropy=pol.glance_entropy(dist0, glance_entropy_cap),
            a_glance_sigma=jnp.exp(heads.glance_log_sigma).mean(-1),
            b_glance_sigma=jnp.exp(heads0.glance_log_sigma).mean(-1),
            # on the model's own component distributions (train.rollout's reason)
            a_glance_barrier=pol.component_log_barrier(pol.HybridDist.from_heads(heads)),
            b_glance_barrier=pol.component_log_barrier(pol.HybridDist.from_heads(heads0)))
        start = jnp.where(begin, t, start)
        return (carry, h, state, start, jnp.ones_like(a_valid)), out

    init = (carry0, h0, state, jnp.zeros((slots,), jnp.int32), jnp.zeros((slots,), bool))
    xs = (jnp.arange(steps, dtype=jnp.int32), jax.random.split(k_steps, steps))
    _, traj = jax.lax.scan(body, init, xs)
    return traj


def returns(traj: StreamTrajectory, gamma) -> tuple[jax.Array, jax.Array]:
    """(G of each A decision, G of each B decision): A's episode continues at the next step's A unless
    A stopped; B's episode always continues at the next step's A. Values past the window are 0 (only
    excluded episodes reach it)."""
    def back(g_next, x):
        a_stop, r_a, r_b = x
        g_a = jnp.where(a_stop, r_a, r_a + gamma * g_next)
        g_b = r_b + gamma * g_next
        return g_a, (g_a, g_b)
    _, (g_a, g_b) = jax.lax.scan(back, jnp.zeros_like(traj.a_reward[0]),
                                 (traj.a_stop, traj.a_reward, traj.b_reward), reverse=True)
    return g_a, g_b


def losses(traj: StreamTrajectory, gamma, value_coef, cls_coef, entropy_coef=0.0,
           barrier_coef=0.0, glance_entropy_coef=0.0, glance_barrier_coef=0.0,
           adv_norm: bool = False) -> tuple[jax.Array, dict]:
    """`train.losses` over the included episodes (see module doc)."""
    g_a, g_b = jax.lax.stop_gradient(returns(traj, gamma))
    ia, ib = traj.a_include, traj.b_include
    episodes = jnp.maximum(ib.sum(), 1)
    s = lambda m, x: jnp.sum(jnp.where(m, x, 0.0))
    # Masked before they are used (train.losses says why): a NaN at an excluded decision, in its value
    # or in the return of its cut-off episode, would reach the gradient through where's zero cotangent.
    v_a, v_b = jnp.where(ia, traj.a_value, 0.0), jnp.where(ib, traj.b_value, 0.0)
    adv_a = jnp.where(ia, g_a - jax.lax.stop_gradient(v_a), 0.0)
    adv_b = jnp.where(ib, g_b - jax.lax.stop_gradient(v_b), 0.0)
    if adv_norm:   # one mean and std over both halves' included steps
        flat = pol.normalize_advantages(jnp.concatenate([adv_a.ravel(), adv_b.ravel()]),
                                        jnp.concatenate([ia.ravel(), ib.ravel()]))
        adv_a, adv_b = flat[:adv_a.size].reshape(adv_a.shape), flat[adv_a.size:].reshape(adv_b.shape)
    policy_loss = -(s(ia, traj.a_log_prob * adv_a) + s(ib, traj.b_log_prob * adv_b)) / episodes
    value_loss = (s(ia, (v_a - g_a) ** 2) + s(ib, (v_b - g_b) ** 2)) / jnp.maximum(
        ia.sum() + ib.sum(), 1)
    cls_loss = s(ia & traj.a_stop, traj.a_cls_ce) / episodes
    entropy = s(ia & ~traj.a_forced, traj.a_entropy) / episodes
    barrier = s(ia & ~traj.a_forced, traj.a_barrier) / episodes
    # executed glances: every B (an episode's first) and every A that did not stop
    glance_entropy = (s(ib, traj.b_glance_entropy) + s(ia & ~traj.a_stop, traj.a_glance_entropy)) / episodes
    glance_barrier = (s(ib, traj.b_glance_barrier) + s(ia & ~traj.a_stop, traj.a_glance_barrier)) / episodes
    glance_sigma = (s(ib, traj.b_glance_sigma) + s(ia & ~traj.a_stop, traj.a_glance_sigma)) / jnp.maximum(
        ib.sum() + jnp.sum(ia & ~traj.a_stop), 1)
    return pol.total_loss(dict(policy_loss=policy_loss, value_loss=value_loss, cls_loss=cls_loss,
                               decision_entropy=entropy, decision_barrier=barrier, glance_entropy=glance_entropy,
                               glance_sigma=glance_sigma, glance_barrier=glance_barrier),
                          value_coef, cls_coef, entropy_coef, barrier_coef, glance_entropy_coef, glance_barrier_coef)


def episode_stats(traj: StreamTrajectory) -> dict:
    """Accuracy, glances and return per included episode, and their number."""
    ia, ib = traj.a_include, traj.b_include
    n = ib.sum()
    d = jnp.maximum(n, 1).astype(jnp.float32)
    glances = ib.sum() + jnp.sum(ia & ~traj.a_stop)
    reward = jnp.sum(jnp.where(ia, traj.a_reward, 0.0)) + jnp.sum(jnp.where(ib, traj.b_reward, 0.0))
    return dict(accuracy=jnp.sum(ia & traj.a_stop & traj.a_correct) / d, glances=glances / d, reward=reward / d,
                episodes=n.astype(jnp.float32))
