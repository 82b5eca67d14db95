"""The paper's model (Sec. III-C, IV-D) in Flax linen: embedding, sequence model, learnable g0, heads.

One module, `HapticModel`, with one method per stage, so the RL rollout can call the stages inside a
`lax.scan` (carry in, carry out) while pre-training encodes whole padded sequences at once:

  embed(pressure, pose) -> g           16x16 -> 2 x (3x3 conv, 8 filters, 2x2 max-pool) -> 128 -> MLP -> 32,
                                        pose 7 -> MLP -> 32, concatenated to g (64)
  begin(batch, capacity) -> carry, h0   the sequence model after the learnable start embedding g0
  advance(carry, g) -> carry, h_t       one more glance
  encode(gs, length) -> h               h after the first `length` glances of gs (pre-training)
  heads(h) -> Heads                     classification, decision (2 logits), glance mean (tanh, [-1, 1]),
                                        value; each a two-layer MLP with hidden 32 and ReLU
  log_sigma()                           the state-independent log std of the glance Gaussian (floored at
                                        ModelConfig.sigma_min when that is > 0); with `state_sigma` a
                                        further head adds a state-dependent term (heads' glance_log_sigma)

The Transformer has no positional encoding: a glance's pose is part of its embedding, and the paper reads
its advantage as invariance to glance order. Its extra learnable token's output is h_t; padding is masked
out of every attention, so buffer contents past `length` cannot change h.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from hapticjax.config import ModelConfig


STATE_SIGMA_RANGE = float(np.log(8.0))   # most |ln sigma(s) - ln sigma_shared| with ModelConfig.state_sigma


@flax.struct.dataclass
class Heads:
    cls_logits: jax.Array       # [..., K]
    decision_logits: jax.Array  # [..., 2] (GLANCE, STOP)
    glance_mean: jax.Array      # [..., d] in [-1, 1]
    value: jax.Array            # [...]
    glance_log_sigma: jax.Array  # [..., d] (the same in every state unless ModelConfig.state_sigma)
    glance_logits: jax.Array | None = None   # [..., M] mixture components (ModelConfig.glance_grid); then
                                             # glance_mean is [..., M, d]


def traced_once(init):
    """`init` (a flax initializer: key, shape, dtype) for use inside traced programs, jitted with the shape
    and dtype static so that jax traces it once per shape (and key type). Why: on every `self.param` of an
    apply, flax checks the existing parameter's shape with a `jax.eval_shape` of its initializer, i.e.
    traces the initializer again, and our programs apply the model at every step they unroll (a tiny
    training run's epoch: ~160 checks). Inside a trace (those checks; a jitted init, where the call is
    inlined) it is one cached call; called eagerly it runs `init` itself, op by op as before (one fused
    program could differ in the last bits). The values are the same bits either way."""
    jitted = jax.jit(init, static_argnums=(1, 2))

    def traced(key, shape, dtype=jnp.float32):
        shape, dtype = tuple(shape), jnp.dtype(dtype)
        return (jitted if isinstance(key, jax.core.Tracer) else init)(key, shape, dtype)

    return traced


LECUN_NORMAL = traced_once(nn.initializers.lecun_normal())
NORMAL_01 = traced_once(nn.initializers.normal(0.1))


@functools.lru_cache(maxsize=None)
def scaled_truncated_normal(scale: float):
    """MLP's last-layer initializer (variance scaling by scale**2, fan in), one per scale."""
    return traced_once(nn.initializers.variance_scaling(scale ** 2, "fan_in", "truncated_normal"))


class MLP(nn.Module):
    """Two-layer perceptron, ReLU on the hidden layer; `out_scale` shrinks the last layer's init so the
    policy heads start near uniform decisions and centred glances."""

    hidden: int
    out: int
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Dense(self.hidden, kernel_init=LECUN_NORMAL)(x))
        return nn.Dense(self.out, kernel_init=scaled_truncated_normal(float(self.out_scale)))(x)


def max_pool_2x2(x):
    """2x2 max-pooling, stride 2, as a reshape + max: the same function as nn.max_pool, with a backward
    pass ~20% cheaper on XLA:CPU (the embedding dominates pre-training time)."""
    n, h, w, c = x.shape
    return x.reshape(n, h // 2, 2, w // 2, 2, c).max(axis=(2, 4))


class Conv3x3(nn.Module):
    """nn.Conv(features, (3, 3), padding="SAME") with the same parameters (`kernel` [3, 3, in,
    features], `bias`), initialisers and function, computed one of two ways. `shifted` (the default):
    nine shifted slices and one contraction. Why: on XLA:CPU a vmap over rows that hold their own kernels
    (vmapped seeds, the b-sweep's (b, seed) rows) turns nn.Conv into a grouped convolution that costs
    ~2x per row what the contraction does, and inside the rollout's scan the contraction is faster even
    for one row; `shifted=False`: lax's convolution, faster for one row's big batches (pre-training one
    seed). docs/performance.md, "Convolutions: shifted slices or lax's"."""
    features: int
    shifted: bool = True

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        kernel = self.param("kernel", LECUN_NORMAL, (3, 3, c, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        if not self.shifted:
            return jax.lax.conv_general_dilated(x, kernel, (1, 1), "SAME",
                                                dimension_numbers=("NHWC", "HWIO", "NHWC")) + bias
        h, w = x.shape[-3:-1]
        xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
        taps = jnp.stack([xp[:, i:i + h, j:j + w, :] for i in range(3) for j in range(3)], axis=-2)
        return jnp.einsum("nhwkc,kcf->nhwf", taps, kernel.reshape(9, c, self.features)) + bias


class Embedding(nn.Module):
    cfg: ModelConfig
    shifted_conv: bool = True   # Conv3x3.shifted

    @nn.compact
    def __call__(self, pressure, pose):
        lead = pressure.shape[:-2]
        x = pressure.reshape((-1,) + pressure.shape[-2:] + (1,))
        for i in range(2):
            # named as nn.Conv's auto-names, so parameter trees (checkpoints) are unchanged
            x = nn.relu(Conv3x3(self.cfg.conv_features, self.shifted_conv, name=f"Conv_{i}")(x))
            x = max_pool_2x2(x)
        x = x.reshape((x.shape[0], -1))
        half = self.cfg.hidden // 2
        m = MLP(self.cfg.pressure_hidden, half)(x)
        q = MLP(self.cfg.pose_hidden, half)(pose.reshape((-1, pose.shape[-1])))
        return jnp.concatenate([m, q], axis=-1).reshape(lead + (self.cfg.hidden,))


def orthogonal_gram_schmidt(key, shape, dtype=jnp.float32):
    """Orthogonal init (orthonormal rows or columns, as flax's `orthogonal`) by Gram-Schmidt in plain XLA
    ops. Flax's default uses a LAPACK QR, and vmapping that over seeds inside the model's init hangs
    XLA:CPU (jax 0.10.2: the program blocks forever on a futex); this keeps `vmap(train)` usable.
    Traced once per shape (`traced_once`): the LSTM cells' recurrent kernels are shape-checked at every
    step of every sequence a program unrolls, and this fori_loop was traced again each time (a tiny
    training run: ~1,400 times, ~10 s of its ~40 s)."""
    return _GRAM_SCHMIDT(key, shape, dtype)


def _gram_schmidt(key, shape, dtype):
    rows, cols = shape[0], int(np.prod(shape[1:]))
    n, m = (cols, rows) if rows > cols else (rows, cols)
    a = jax.random.normal(key, (n, m), jnp.float32)

    def body(i, q):
        v = a[i]
        for _ in range(2):  # "twice is enough" for float32 orthogonality
            v = v - q.T @ (q @ v)
        return q.at[i].set(v / jnp.linalg.norm(v))

    q = jax.lax.fori_loop(0, n, body, jnp.zeros((n, m), jnp.float32))
    q = q.T if rows > cols else q
    return q.reshape(shape).astype(dtype)


_GRAM_SCHMIDT = traced_once(_gram_schmidt)


class LSTMSequence(nn.Module):
    """Stacked LSTM cells (HAM's sequence model); carry = ((c, h) per layer)."""

    cfg: ModelConfig

    def setup(self):
        self.cells = [nn.OptimizedLSTMCell(self.cfg.hidden, kernel_init=LECUN_NORMAL,
                                           recurrent_kernel_init=orthogonal_gram_schmidt,
                                           name=f"cell{i}") for i in range(self.cfg.num_layers)]

    def init_carry(self, lead: tuple[int, ...], capacity: int):
        z = jnp.zeros(lead + (self.cfg.hidden,), jnp.float32)
        return tuple((z, z) for _ in self.cells)

    def advance(self, carry, g):
        new, x = [], g
        for cell, c in zip(self.cells, carry):
            c, x = cell(c, x)
            new.append(c)
        return tuple(new), x

    def encode(self, tokens, valid):
        """h after the valid prefix of `tokens` ([..., L, H]; valid is a prefix mask)."""
        carry = self.init_carry(tokens.shape[:-2], tokens.shape[-2])
        length = valid.sum(-1)
        h_out = jnp.zeros(tokens.shape[:-2] + (self.cfg.hidden,), jnp.float32)
        for t in range(tokens.shape[-2]):
            carry, h = self.advance(carry, tokens[..., t, :])
            h_out = jnp.where((length == t + 1)[..., None], h, h_out)
        return h_out


class EncoderBlock(nn.Module):
    cfg: ModelConfig

    @nn.compact
    def __call__(self, x, key_valid):
        mask = key_valid[..., None, None, :]  # [..., heads, q, k], broadcast over heads and queries
        y = nn.LayerNorm()(x)
        y = nn.MultiHeadDotProductAttention(num_heads=self.cfg.num_heads, qkv_features=self.cfg.hidden,
                                            kernel_init=LECUN_NORMAL)(
            y, y, mask=mask)
        x = x + y
        y = nn.LayerNorm()(x)
        out = nn.Dense(self.cfg.hidden, kernel_init=LECUN_NORMAL)   # made first: Dense_0, as ever (checkpoints)
        y = out(nn.relu(nn.Dense(self.cfg.ff_hidden, kernel_init=LECUN_NORMAL)(y)))
        return x + y


class TransformerSequence(nn.Module):
    """Pre-LayerNorm encoder blocks over [token, g0, g1, ...]; carry = (buffer [..., L, H], length)."""

    cfg: ModelConfig

    def setup(self):
        self.token = self.param("token", NORMAL_01, (self.cfg.hidden,))
        self.blocks = [EncoderBlock(self.cfg, name=f"block{i}") for i in range(self.cfg.num_layers)]
        self.norm = nn.LayerNorm()

    def init_carry(self, lead: tuple[int, ...], capacity: int):
        return (jnp.zeros(lead + (capacity, self.cfg.hidden), jnp.float32), jnp.zeros(lead, jnp.int32))

    def advance(self, carry, g):
        buf, length = carry
        slot = jnp.arange(buf.shape[-2]) == length[..., None]
        buf = jnp.where(slot[..., None], g[..., None, :], buf)
        length = length + 1
        return (buf, length), self.encode(buf, jnp.arange(buf.shape[-2]) < length[..., None])

    def encode(self, tokens, valid):
        lead = tokens.shape[:-2]
        tok = jnp.broadcast_to(self.token, lead + (1, self.cfg.hidden))
        x = jnp.concatenate([tok, tokens], axis=-2)
        key_valid = jnp.concatenate([jnp.ones(lead + (1,), bool), valid], axis=-1)
        for block in self.blocks:
            x = block(x, key_valid)
        return self.norm(x[..., 0, :])


class HapticModel(nn.Module):
    """`pose_mean`, `pose_scale` and `pressure_scale` standardise the inputs (fixed, from the table: the
    z-height that tells features apart varies by millimetres, far below the MLP's natural scale)."""

    cfg: ModelConfig
    num_classes: int
    action_dim: int = 2
    pose_mean: tuple = (0.0,) * 7
    pose_scale: tuple = (1.0,) * 7
    pressure_scale: float = 1.0
    shifted_conv: bool = True   # how the embedding convolves (Conv3x3.shifted); the same parameters either way

    def setup(self):
        c = self.cfg
        self.embedding = Embedding(c, self.shifted_conv)
        self.sequence = LSTMSequence(c) if c.seq == "lstm" else TransformerSequence(c)
        self.g0 = self.param("g0", NORMAL_01, (c.hidden,))
        self.cls_head = MLP(c.head_hidden, self.num_classes)
        self.decision_head = MLP(c.head_hidden, 2, out_scale=0.1)
        if c.glance_grid:
            # M = glance_grid^d components, each mean starting at a cell centre of a uniform grid over
            # the exploration area [-1, 1]^d (offsets in atanh space, so means stay in [-1, 1])
            self.num_components = c.glance_grid ** self.action_dim
            self.glance_head = MLP(c.head_hidden, self.num_components * (self.action_dim + 1), out_scale=0.1)
        else:
            self.glance_head = MLP(c.head_hidden, self.action_dim, out_scale=0.1)
        self.value_head = MLP(c.head_hidden, 1)
        # With a floor the parameter is ln(sigma - sigma_min), started where sigma = exp(init_log_sigma).
        init = c.init_log_sigma if c.sigma_min == 0 else float(np.log(np.exp(c.init_log_sigma) - c.sigma_min))
        self.log_sigma_param = self.param("log_sigma", nn.initializers.constant(init), (self.action_dim,))
        if c.state_sigma:
            self.sigma_head = MLP(c.head_hidden, self.action_dim, out_scale=0.1)

    def embed(self, pressure, pose):
        pose = (pose - jnp.asarray(self.pose_mean, jnp.float32)) * jnp.asarray(self.pose_scale, jnp.float32)
        return self.embedding(pressure * self.pressure_scale, pose)

    def begin(self, lead: tuple[int, ...], capacity: int):
        carry = self.sequence.init_carry(tuple(lead), capacity)
        return self.sequence.advance(carry, jnp.broadcast_to(self.g0, tuple(lead) + self.g0.shape))

    def advance(self, carry, g):
        return self.sequence.advance(carry, g)

    def encode(self, gs, length):
        """h after g0 and the first `length` of gs ([..., T, H]); length 0 is h0."""
        lead = gs.shape[:-2]
        tokens = jnp.concatenate([jnp.broadcast_to(self.g0, lead + (1, self.cfg.hidden)), gs], axis=-2)
        valid = jnp.arange(tokens.shape[-2]) <= jnp.asarray(length)[..., None]
        return self.sequence.encode(tokens, valid)

    def heads(self, h, detach_value: bool = True, detach_policy: bool = False):
        """Policy, classifier and baseline on h. The baseline sees stop_gradient(h) by default, so the MSE
        regression shapes only its own head, not the representation the classifier and policy share.
        `detach_policy` does the same for the decision and glance heads (train.py's default: the
        REINFORCE gradient then trains the policy heads only, and the representation is the
        classifier's)."""
        hv = jax.lax.stop_gradient(h) if detach_value else h
        hp = jax.lax.stop_gradient(h) if detach_policy else h
        mean, logits = self._glance(hp)
        if self.cfg.state_sigma:
            # bounded: sigma(s) within [1/8, 8] x the shared part, so a bonus on the entropy cannot
            # drive it to infinity where the env's clipping leaves REINFORCE nothing to push back with
            log_sigma = self._floor(self.log_sigma_param + STATE_SIGMA_RANGE * jnp.tanh(self.sigma_head(hp)))
        else:
            log_sigma = jnp.broadcast_to(self.log_sigma(), hp.shape[:-1] + (self.action_dim,))
        return Heads(cls_logits=self.cls_head(h), decision_logits=self.decision_head(hp), glance_mean=mean,
                     value=self.value_head(hv)[..., 0], glance_log_sigma=log_sigma, glance_logits=logits)

    def _glance(self, hp):
        """(glance mean [..., d] and None) or, for a mixture, (means [..., M, d], component logits [..., M])."""
        out = self.glance_head(hp)
        if not self.cfg.glance_grid:
            return jnp.tanh(out), None
        m, d = self.num_components, self.action_dim
        offsets = out[..., m:].reshape(out.shape[:-1] + (m, d))
        return jnp.tanh(jnp.asarray(np.arctanh(grid_anchors(self.cfg.glance_grid, d)), jnp.float32) + offsets), out[..., :m]

    def _floor(self, log_sigma):
        if self.cfg.sigma_min == 0:
            return log_sigma
        return jnp.log(self.cfg.sigma_min + jnp.exp(log_sigma))

    def log_sigma(self):
        """The state-independent part (all of it unless state_sigma), floored."""
        return self._floor(self.log_sigma_param)

    def __call__(self, pressure, pose):
        """Touches every parameter (used by init): pressure [B, T, 16, 16], pose [B, T, 7]."""
        g = self.embed(pressure, pose)
        h = self.encode(g, jnp.full(g.shape[:-2], g.shape[-2]))
        carry, h0 = self.begin(g.shape[:-2], g.shape[-2] + 1)
        carry, h1 = self.advance(carry, g[..., 0, :])
        return self.heads(h + h0 + h1), self.log_sigma()


def grid_anchors(k: int, d: int) -> np.ndarray:
    """[k^d, d] cell centres of a k^d grid over [-1, 1]^d (first dimension slowest)."""
    axis = (2.0 * np.arange(k) + 1.0) / k - 1.0
    return np.stack(np.meshgrid(*([axis] * d), indexing="ij"), axis=-1).reshape(-1, d)


def input_norm(table) -> dict:
    """Input standardisation constants of a GlanceTable (plain floats, so the module stays hashable)."""
    pose = np.asarray(table.pose, np.float64).reshape(-1, table.pose.shape[-1])
    pressure = np.asarray(table.pressure, np.float64)
    return dict(pose_mean=tuple(float(v) for v in pose.mean(0)),
                pose_scale=tuple(float(1.0 / max(v, 1e-3)) for v in pose.std(0)),
                pressure_scale=float(1.0 / max(pressure.std(), 1e-3)))


def make_model(cfg: ModelConfig, num_classes: int, action_dim: int = 2, norm: dict | None = None) -> HapticModel:
    return HapticModel(cfg, num_classes, action_dim, **(norm or {}))


def model_for_table(cfg: ModelConfig, table) -> HapticModel:
    return make_model(cfg, table.num_objects, table.lo.shape[0], input_norm(table))


def init_params(model: HapticModel, key: jax.Array, pressure_shape=(16, 16), pose_dim: int = 7) -> Any:
    pressure = jnp.zeros((1, 2) + tuple(pressure_shape), jnp.float32)
    pose = jnp.zeros((1, 2, pose_dim), jnp.float32)
    return model.init(key, pressure, pose)["params"]
