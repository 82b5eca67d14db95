"""The hybrid policy of Sec. III-B.2: a categorical STOP/GLANCE decision times a diagonal Gaussian glance.

log pi(a | s) = log pi_d(a_d | s) + log pi_g(a_g | s)   (Eq. 4)

Two terms drop out where they are not the agent's choice: a forced decision (N_max reached, or fixed-N
mode) has no log pi_d term, and the glance of a STOP action (never executed, so it cannot affect the
return) has no log pi_g term. Both are masks on Eq. 4 rather than a different distribution, which keeps
the estimator unbiased and removes pure noise from it.

With `component_logits` (ModelConfig.glance_grid > 0, a deviation from the paper) the glance is a
mixture: a categorical over M components, each a Gaussian around its own mean with the shared sigma,
so the policy can jump between far-apart regions (sockets) instead of sliding one mean across the gaps
between them. log pi_g is then the exact mixture density of the executed glance (a log-sum-exp over the
components), so Eq. 4 and the masks stay as they are.
"""

from __future__ import annotations

import math

import flax.struct
import jax
import jax.numpy as jnp

from hapticjax.env import GLANCE, STOP

# A Python float, not jnp.log(...): a jax computation at import time starts the backend, after which
# jax.distributed.initialize refuses to run (and it compiled a program on every import). Weakly typed
# either way, so float32 programs see the same constant.
_LOG_2PI = math.log(2.0 * math.pi)


@flax.struct.dataclass
class HybridDist:
    decision_logits: jax.Array  # [..., 2]
    mean: jax.Array             # [..., d], or [..., M, d] with component_logits
    log_sigma: jax.Array        # [..., d] or [d] (broadcasts against the glance)
    component_logits: jax.Array | None = None   # [..., M]: a mixture glance; None: one Gaussian

    @classmethod
    def from_heads(cls, heads, mixture_temperature=None) -> "HybridDist":
        """The policy's distribution from networks.Heads; with `mixture_temperature` T a mixture's
        component logits divided by T (training's annealed component choice, train.mixture_temperature)."""
        logits = heads.glance_logits
        if logits is not None and mixture_temperature is not None:
            logits = logits / mixture_temperature
        return cls(heads.decision_logits, heads.glance_mean, heads.glance_log_sigma, logits)


def _pick(mean: jax.Array, component: jax.Array) -> jax.Array:
    """mean[..., component, :] for a [...] component index."""
    return jnp.take_along_axis(mean, component[..., None, None], axis=-2)[..., 0, :]


def sample(key: jax.Array, dist: HybridDist) -> tuple[jax.Array, jax.Array]:
    """(decision int32, glance [..., d]); the glance is not clipped (the env clips what it executes)."""
    k_d, k_g = jax.random.split(key)
    decision = jax.random.categorical(k_d, dist.decision_logits).astype(jnp.int32)
    mean = dist.mean
    if dist.component_logits is not None:
        k_g, k_c = jax.random.split(k_g)
        mean = _pick(mean, jax.random.categorical(k_c, dist.component_logits))
    eps = jax.random.normal(k_g, mean.shape)
    return decision, mean + jnp.exp(dist.log_sigma) * eps


ACTION_PARTS = ("decision", "component", "noise")


def sample_parts(key: jax.Array, dist: HybridDist, parts) -> tuple[jax.Array, jax.Array]:
    """An action with only the `parts` (of ACTION_PARTS) sampled, the rest at their mode: the decision
    (else argmax), a mixture's component (else the most probable) and the Gaussian noise (else none).
    All three: exactly `sample`'s action for the same key; none: exactly `mode`'s. What the sampled
    policy owes to each part (experiments/action_parts.py)."""
    unknown = set(parts) - set(ACTION_PARTS)
    if unknown:
        raise ValueError(f"unknown action parts {sorted(unknown)}; use {', '.join(ACTION_PARTS)}")
    k_d, k_g = jax.random.split(key)
    decision = (jax.random.categorical(k_d, dist.decision_logits) if "decision" in parts
                else jnp.argmax(dist.decision_logits, axis=-1)).astype(jnp.int32)
    mean = dist.mean
    if dist.component_logits is not None:
        k_g, k_c = jax.random.split(k_g)
        mean = _pick(mean, jax.random.categorical(k_c, dist.component_logits) if "component" in parts
                     else jnp.argmax(dist.component_logits, axis=-1))
    if "noise" in parts:
        mean = mean + jnp.exp(dist.log_sigma) * jax.random.normal(k_g, mean.shape)
    return decision, mean


def mode(dist: HybridDist) -> tuple[jax.Array, jax.Array]:
    """The deterministic action used for evaluation: argmax decision, mean glance (of the most probable
    component for a mixture)."""
    mean = dist.mean
    if dist.component_logits is not None:
        mean = _pick(mean, jnp.argmax(dist.component_logits, axis=-1))
    return jnp.argmax(dist.decision_logits, axis=-1).astype(jnp.int32), mean


def decision_log_prob(dist: HybridDist, decision: jax.Array) -> jax.Array:
    logp = jax.nn.log_softmax(dist.decision_logits, axis=-1)
    return jnp.take_along_axis(logp, decision[..., None].astype(jnp.int32), axis=-1)[..., 0]


def glance_log_prob(dist: HybridDist, glance: jax.Array) -> jax.Array:
    """log pi_g(glance | s): the Gaussian's density, or the mixture's (log-sum-exp over components)."""
    if dist.component_logits is None:
        return _gaussian_log_prob(glance, dist.mean, dist.log_sigma)
    per = _gaussian_log_prob(glance[..., None, :], dist.mean, jnp.asarray(dist.log_sigma)[..., None, :])  # [..., M]
    return jax.nn.logsumexp(jax.nn.log_softmax(dist.component_logits, axis=-1) + per, axis=-1)


def _gaussian_log_prob(x, mean, log_sigma):
    """sum_i log N(x_i | mean_i, exp(log_sigma_i)) over the last axis (broadcasting)."""
    z = (x - mean) * jnp.exp(-log_sigma)
    return jnp.sum(-0.5 * z * z - log_sigma - 0.5 * _LOG_2PI, axis=-1)


def log_prob(dist: HybridDist, decision: jax.Array, glance: jax.Array, decision_forced=False) -> jax.Array:
    """Eq. 4 with the masks above: the decision term unless forced, the glance term only on GLANCE."""
    lp_d = jnp.where(decision_forced, 0.0, decision_log_prob(dist, decision))
    lp_g = jnp.where(decision == GLANCE, glance_log_prob(dist, glance), 0.0)
    return lp_d + lp_g


def decision_log_barrier(dist: HybridDist) -> jax.Array:
    """mean_a log pi_d(a | s) [...]: minus the cross-entropy of pi_d from the uniform decision, <= log 1/2.
    As a bonus it keeps both decisions explored: its gradient on a logit is 1/2 - pi_d(a), which does not
    vanish as pi_d(STOP) -> 0, whereas the entropy's (and REINFORCE's own) is proportional to pi_d(STOP);
    a REINFORCE push of size |A| then settles near pi_d ~ coef / |A| instead of at 0."""
    return jnp.mean(jax.nn.log_softmax(dist.decision_logits, axis=-1), axis=-1)


def component_log_barrier(dist: HybridDist) -> jax.Array:
    """mean_m log pi(m | s) [...] of the mixture's component choice (0 without a mixture): as a bonus it
    keeps every component sampled now and then, for the reason `decision_log_barrier` keeps STOP alive:
    a region the policy never glances at is never learnt to be worth glancing at."""
    if dist.component_logits is None:
        return jnp.zeros(dist.decision_logits.shape[:-1])
    return jnp.mean(jax.nn.log_softmax(dist.component_logits, axis=-1), axis=-1)


def glance_entropy(dist: HybridDist, sigma_cap: float | None = None) -> jax.Array:
    """H(pi_g) [...] with each sigma_i counted as at most `sigma_cap`: as a bonus it pushes sigma up only
    while sigma < sigma_cap. Uncapped, it pushed sigma past the exploration area, where the env clips
    every glance to the edge and REINFORCE cannot push back (sigma ~70 on the composite set)."""
    ls = dist.log_sigma if sigma_cap is None else jnp.minimum(dist.log_sigma, jnp.log(sigma_cap))
    return jnp.sum(ls + 0.5 * (1.0 + _LOG_2PI), axis=-1)


def entropy(dist: HybridDist) -> tuple[jax.Array, jax.Array]:
    """(decision entropy [...], glance entropy [...]) in nats (the glance's [] for a [d] log_sigma)."""
    logp = jax.nn.log_softmax(dist.decision_logits, axis=-1)
    h_d = -jnp.sum(jnp.exp(logp) * logp, axis=-1)
    return h_d, glance_entropy(dist)


__all__ = ["HybridDist", "sample", "mode", "log_prob", "decision_log_prob", "glance_log_prob", "entropy",
           "decision_log_barrier", "component_log_barrier", "glance_entropy", "normalize_advantages", "total_loss",
           "sample_parts", "ACTION_PARTS",
           "GLANCE", "STOP"]


def normalize_advantages(adv, mask):
    """(adv - mean) / std over the `mask`ed steps of the batch (1e-8 keeps an all-equal batch finite).
    Makes the policy gradient's size independent of the reward's scale: at a small b the returns of
    right answers differ only by 2b/N_max per glance, so unnormalized their signal is tiny next to the
    exploration bonuses (TrainConfig.adv_norm; train.losses and stream.losses)."""
    n = jnp.maximum(mask.sum(), 1)
    mean = jnp.sum(jnp.where(mask, adv, 0.0)) / n
    var = jnp.sum(jnp.where(mask, (adv - mean) ** 2, 0.0)) / n
    return (adv - mean) / (jnp.sqrt(var) + 1e-8)


def total_loss(parts: dict, value_coef, cls_coef, entropy_coef, barrier_coef, glance_entropy_coef,
               glance_barrier_coef) -> tuple[jax.Array, dict]:
    """(the minimised total, `parts`) of one update's loss terms (train.losses and stream.losses): the
    policy gradient, the weighted value and classifier losses, minus the weighted exploration bonuses."""
    total = (parts["policy_loss"] + value_coef * parts["value_loss"] + cls_coef * parts["cls_loss"]
             - entropy_coef * parts["decision_entropy"] - barrier_coef * parts["decision_barrier"]
             - glance_entropy_coef * parts["glance_entropy"] - glance_barrier_coef * parts["glance_barrier"])
    return total, parts
