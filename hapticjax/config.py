"""Frozen run configuration: what a training run is, validated once, saved as config.json.

Static values (shapes, scan lengths, layer sizes) live here; the values users sweep (b, seed) are passed
to the jitted functions as traced arguments, so a config describes a family of runs that vmap together.
Every check raises `ConfigError` with a one-line message, which the CLI turns into exit status 2.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

SEQ_MODELS = ("lstm", "transformer")
ROLLOUTS = ("episodes", "stream")

# Upper bounds (why: EnvConfig, TrainConfig, PretrainConfig): past them a run cannot be held in memory
# (or the value is a typo); rejected before anything is built.
N_MAX_LIMIT = 100
GRID_LIMIT = 512
PARALLEL_EPISODES_LIMIT = 2 ** 20
PRETRAIN_SEQUENCES_LIMIT = 1_000_000


class ConfigError(ValueError):
    """An invalid configuration value; the message is one line naming the field."""


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The task (paper Sec. III-A). `fixed_n` = 0 is the dynamic (learned STOP) task; 1..n_max forces
    exactly that many glances (the HAM baseline). `min_glances` forces GLANCE before that many glances (1 by
default: a classification from g0 alone is a guess, and letting the untrained policy guess makes the
STOP decision collapse before the classifier is good enough to be worth stopping for). Noise options are off by default: `pose_noise` is the std
    (m) of the executed glance position around the commanded one, per glance; `object_offset` is the half
    width (m) of a uniform per-episode shift of the object in the glance plane.

    Bounds. `n_max` <= N_MAX_LIMIT (100; the paper's is 10): every episode is a static scan of n_max + 1
    steps (the work per update grows with n_max however early episodes stop), and the Transformer's
    carry is a buffer of n_max + 1 glances saved at every step for the gradient, so an update's memory
    grows with n_max^2: XLA's temporaries for one 25-episode update (`memory_analysis()` of the compiled
    `make_train(config, table).epoch_fn`, grid 7, 2-core CPU) are 32 MiB at n_max = 10 and 402 MiB at 40,
    ~2.4 GiB at 100 by that law, per seed and per 25 episodes (the LSTM's grow linearly: 7.3 MiB at 10,
    67 MiB at 100). `grid` <= GRID_LIMIT (512): the device-resident table is K x grid^2 x (16 x 16 + 7) float32s, 3.6 GB for the 13 composite
    objects at 512, whose cells (0.6 mm over the 30 cm exploration area) are 8x finer than the taxel
    pitch (5 mm, grid 61's cell); the 2-core CPU builds 173 glances/s, so grid 512 would take 5.5 h.

    `grid` is one int (that many cells per glance parameter; a mesh set also gets phi cells,
    world.glance.default_phi_cells) or cells per axis, (gx, gy) or, for a mesh set, (gx, gy, gphi)
    (gphi = 1: no phi axis). A JSON list is read as a tuple.

    The authors' noise model for mesh sets (env.py): `obs_noise_pos` (m) and `obs_noise_rot` (degrees)
    are the std of the noise on the *observed* pad pose, `random_shift` the per-episode random cell
    shift of the object; None (the default) means the authors' values for a mesh set (2 mm, 1.5
    degrees, on) and off for the composite and HAM sets, resolved when the config is made (so
    config.json holds the values)."""

    objects: str = "composite"
    grid: int | tuple = 61
    b: float = 0.25
    n_max: int = 10
    fixed_n: int = 0
    min_glances: int = 1
    r_correct: float = 1.0
    r_wrong: float = -1.0
    pose_noise: float = 0.0
    object_offset: float = 0.0
    obs_noise_pos: float | None = None
    obs_noise_rot: float | None = None
    random_shift: bool | None = None

    def __post_init__(self):
        _check(isinstance(self.objects, str) and bool(self.objects), "objects: must be a non-empty string")
        kind = self.objects
        if self.objects not in ("composite", "ham"):
            from hapticjax.world.objects import ObjectSetError, load_object_set
            try:
                kind = load_object_set(self.objects).kind
            except ObjectSetError as e:
                raise ConfigError(f"objects: {e}") from None
        if isinstance(self.grid, list):
            object.__setattr__(self, "grid", tuple(self.grid))
        if isinstance(self.grid, tuple):
            axes = 3 if kind == "mesh" else 2
            _check(2 <= len(self.grid) <= axes and all(_is_int(g) for g in self.grid)
                   and all(2 <= g <= GRID_LIMIT for g in self.grid[:2])
                   and all(1 <= g <= GRID_LIMIT for g in self.grid[2:]),
                   f"grid: cells per glance parameter, x and y in 2..{GRID_LIMIT}"
                   + (f", phi in 1..{GRID_LIMIT}" if kind == "mesh" else f" (the {kind} set has 2 parameters)")
                   + f", got {self.grid!r}")
        else:
            _check(_is_int(self.grid) and 2 <= self.grid <= GRID_LIMIT,
                   f"grid: must be an integer in 2..{GRID_LIMIT} (the table holds K x grid^2 glances), got {self.grid!r}")
        mesh = kind == "mesh"
        for name, on in (("obs_noise_pos", 0.002), ("obs_noise_rot", 1.5), ("random_shift", True)):
            if getattr(self, name) is None:
                object.__setattr__(self, name, on if mesh else type(on)(0))
        _check(_is_num(self.obs_noise_pos) and self.obs_noise_pos >= 0, "obs_noise_pos: must be >= 0 (metres)")
        _check(_is_num(self.obs_noise_rot) and self.obs_noise_rot >= 0, "obs_noise_rot: must be >= 0 (degrees)")
        _check(isinstance(self.random_shift, bool), "random_shift: must be true or false")
        _check(_is_num(self.b) and 0.0 < self.b < 1.0, f"b: must lie in the open interval (0, 1), got {self.b!r}")
        _check(_is_int(self.n_max) and 1 <= self.n_max <= N_MAX_LIMIT,
               f"n_max: must be an integer in 1..{N_MAX_LIMIT} (every episode is a scan of n_max + 1 steps; "
               f"the paper's is 10), got {self.n_max!r}")
        _check(_is_int(self.fixed_n) and 0 <= self.fixed_n,
               f"fixed_n: must be 0 (dynamic) or a number of glances >= 1, got {self.fixed_n!r}")
        _check(self.fixed_n <= self.n_max,
               f"fixed_n: {self.fixed_n} glances contradicts n_max = {self.n_max} (need fixed_n <= n_max)")
        _check(_is_int(self.min_glances) and 0 <= self.min_glances <= self.n_max,
               f"min_glances: must be an integer in 0..n_max, got {self.min_glances!r}")
        _check(_is_num(self.r_correct) and _is_num(self.r_wrong) and self.r_correct > self.r_wrong,
               "r_correct must be greater than r_wrong")
        _check(_is_num(self.pose_noise) and self.pose_noise >= 0, "pose_noise: must be >= 0 (metres)")
        _check(_is_num(self.object_offset) and self.object_offset >= 0, "object_offset: must be >= 0 (metres)")

    @property
    def noisy(self) -> bool:
        """Whether an episode is a random function of the object (noise or offsets on): evaluation
        then runs many episodes per object (evaluate.py)."""
        return (self.pose_noise > 0 or self.object_offset > 0 or self.obs_noise_pos > 0 or self.obs_noise_rot > 0
                or self.random_shift)

    @property
    def horizon(self) -> int:
        """The most glances an episode can take: the static scan length is horizon + 1 decisions."""
        return self.fixed_n if self.fixed_n else self.n_max

    @property
    def penalty(self) -> float:
        """Eq. 2: p = -(2 r_c+ / N_max) b (the traced twin is `env.EnvParams.penalty`)."""
        return -(2.0 * self.r_correct / self.n_max) * self.b


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Network sizes of paper Sec. IV-D. `init_log_sigma` starts the glance Gaussian wide enough to cover
    the exploration area (Fig. 7 starts from a centred random distribution). `sigma_min` > 0 floors the
    glance std (sigma = sigma_min + exp(learned)), in the glance units of [-1, 1]; 0 is the paper's free
    ln sigma (a deviation when set: it keeps the glance policy exploring after it settled, see
    docs/method.md). `state_sigma`: a head adds a state-dependent term to ln sigma (the paper's sigma is
    state-independent; a deviation when set). `glance_grid` = k > 0: the glance is a mixture of k^d
    Gaussians (shared sigma) whose means start at the cell centres of a k^d grid over the exploration
    area, with a state-dependent choice among them (policy.py; a deviation: the paper's glance is one
    Gaussian)."""

    seq: str = "lstm"
    hidden: int = 64
    head_hidden: int = 32
    conv_features: int = 8
    pressure_hidden: int = 64
    pose_hidden: int = 32
    num_layers: int = 2
    num_heads: int = 2
    ff_hidden: int = 128
    init_log_sigma: float = -0.7
    sigma_min: float = 0.0
    state_sigma: bool = False
    glance_grid: int = 3

    def __post_init__(self):
        _check(self.seq in SEQ_MODELS, f"seq: unknown sequence model {self.seq!r}; use one of {', '.join(SEQ_MODELS)}")
        for name in ("hidden", "head_hidden", "conv_features", "pressure_hidden", "pose_hidden",
                     "num_layers", "num_heads", "ff_hidden"):
            v = getattr(self, name)
            _check(_is_int(v) and v >= 1, f"{name}: must be an integer >= 1, got {v!r}")
        _check(self.hidden % 2 == 0, f"hidden: must be even (pressure and pose halves), got {self.hidden}")
        _check(self.hidden % self.num_heads == 0,
               f"num_heads: {self.num_heads} does not divide hidden = {self.hidden}")
        _check(_is_num(self.init_log_sigma), "init_log_sigma: must be a number")
        _check(_is_num(self.sigma_min) and self.sigma_min >= 0, f"sigma_min: must be >= 0, got {self.sigma_min!r}")
        _check(isinstance(self.state_sigma, bool), "state_sigma: must be true or false")
        _check(_is_int(self.glance_grid) and 0 <= self.glance_grid <= 8,
               f"glance_grid: must be 0 (one Gaussian) or components per glance dimension in 1..8, got {self.glance_grid!r}")
        _check(self.sigma_min < math.exp(self.init_log_sigma),
               f"sigma_min: {self.sigma_min} must be below the initial sigma exp(init_log_sigma) = "
               f"{math.exp(self.init_log_sigma):.3f}")


@dataclasses.dataclass(frozen=True)
class PretrainConfig:
    """Classifier pre-training on random glance sequences (Sec. III-D, IV-E). `epochs` passes over the
    generated set; 0 skips pre-training (an ablation, not the paper's protocol). `sequences_per_object`
    <= PRETRAIN_SEQUENCES_LIMIT (10^6, 100x the paper's): the glance positions are drawn at once."""

    sequences_per_object: int = 10000
    min_len: int = 1
    max_len: int = 8
    epochs: int = 1
    batch_size: int = 256
    lr: float = 2e-3

    def __post_init__(self):
        _check(_is_int(self.sequences_per_object) and 1 <= self.sequences_per_object <= PRETRAIN_SEQUENCES_LIMIT,
               f"sequences_per_object: must be an integer in 1..{PRETRAIN_SEQUENCES_LIMIT:,}, "
               f"got {self.sequences_per_object!r}")
        _check(_is_int(self.min_len) and _is_int(self.max_len) and 1 <= self.min_len <= self.max_len,
               f"min_len/max_len: need 1 <= min_len <= max_len, got {self.min_len}, {self.max_len}")
        _check(_is_int(self.epochs) and self.epochs >= 0, f"pretrain epochs: must be >= 0, got {self.epochs!r}")
        _check(_is_int(self.batch_size) and self.batch_size >= 1, "pretrain batch_size: must be >= 1")
        _check(_is_num(self.lr) and self.lr > 0, "pretrain lr: must be > 0")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """REINFORCE with a learned baseline (Sec. III-B). An epoch's `episodes` are split into
    `episodes // batch_size` sequential updates, each on freshly sampled on-policy episodes.
    `rollout`: "episodes" (the default) runs `batch_size` whole episodes per update in a scan of
    N_max + 1 steps; "stream" (stream.py) runs `batch_size` slots of `stream_steps` glances each with
    auto-reset (default 4 (horizon + 1)), so an update holds several episodes per slot and the epoch's
    episode count is what the policy's episode lengths make of it (reported as `episodes`).
    `lr_final`: both learning rates follow a cosine from their value down to `lr_final` times it over
    the run's updates (1 keeps them constant). `policy_trunk_grad`: whether the REINFORCE gradient
    flows from the decision and glance heads into g0, the embedding and the sequence model (off by
    default: those are trained by the classifier's cross-entropy, see docs/method.md). `barrier_coef`:
    weight of the decision log-barrier bonus (policy.decision_log_barrier), which keeps STOP from dying
    where the entropy bonus cannot. `glance_entropy_coef`: weight of the glance Gaussian's entropy bonus
    per executed glance (0, the paper's: only the decision entropy has a bonus), which pushes sigma up
    only while it is below `glance_entropy_cap` (glance units of [-1, 1]). `glance_barrier_coef`: weight
    of the log-barrier on a mixture glance's component choice (policy.component_log_barrier; needs
    ModelConfig.glance_grid). `b_start` > 0: a curriculum on b, training epoch e with
    train.b_at (a linear ramp from b_start to the run's b over the first `b_ramp` x epochs; a b at or
    below b_start trains as it is); evaluation always uses the run's b. `reg_b_ref` > 0: below this
    training b the decision regularizers (entropy_coef, barrier_coef) shrink in proportion to b
    (train.decision_reg_scale), so they stay the same size relative to the glance penalty 2b/N_max
    that they compete with; at or above it they apply as given (0: always as given). `reg_final` < 1:
    every exploration bonus (decision entropy and log-barrier, glance entropy, component log-barrier)
    decays on the learning rates' cosine to `reg_final` x its coefficient by the last update
    (train.bonus_anneal; 1: constant), so the stochastic policy that training samples ends near the
    deterministic one that is evaluated. `sigma_final` > 0: the glance std's shared parameter is held
    below a cap that falls on the same cosine (in ln sigma) from exp(ModelConfig.init_log_sigma) to
    `sigma_final` by the last update (train.sigma_cap; 0: no cap, the paper's free sigma): where the
    sampled policy finds its object by its spread (a random shift, docs/ycb.md), the means must
    learn the search the deterministic policy then runs. `mixture_temp_final` < 1: the training
    rollouts draw a mixture glance's component from softmax(logits / T), T falling on the same cosine
    (in ln T) from 1 to `mixture_temp_final` by the last update (train.mixture_temperature; 1: the
    model's own distribution; the default, None, resolves when the Config is made: MESH_MIXTURE_TEMP
    where the env shifts the object at random and the glance is a mixture, else 1), so the component
    training ends up sampling is the most probable one,
    the one the deterministic policy takes (docs/ycb.md: the component choice is what the sampled
    policy's search is made of); the component log-barrier and evaluation use the model's own
    distribution. `adv_norm`: the policy gradient's advantages normalized to
    mean 0 and std 1 over each update's steps (policy.normalize_advantages; on by default since it put
    every seed at the optimum at every b of the held-out sweep, docs/method.md; off: the paper's raw G - v).
    `eval_episodes` / `final_eval_episodes`: stochastic-policy episodes per object in the evaluation after
    every epoch / at the end (and deterministic repeats when noise is on).
    `epochs` and `episodes` are not bounded: the updates run one after another, so they cost time, not
    memory; `batch_size` (times Config.seeds: the episodes of one vmapped update) is bounded by
    PARALLEL_EPISODES_LIMIT, 2^20: 64 x the largest batch that fit one 80 GB H100 (LSTM, 16384;
    docs/performance.md), room for the batch axis sharded over many devices."""

    epochs: int = 200
    episodes: int = 1000
    batch_size: int = 25
    lr: float = 1e-3
    sigma_lr: float = 1e-2
    gamma: float = 1.0
    value_coef: float = 0.5
    cls_coef: float = 1.0
    entropy_coef: float = 0.01
    max_grad_norm: float = 1.0
    eval_episodes: int = 10
    final_eval_episodes: int = 100
    rollout: str = "episodes"
    stream_steps: int = 0
    lr_final: float = 0.1
    policy_trunk_grad: bool = False
    barrier_coef: float = 0.01
    glance_entropy_coef: float = 0.0
    glance_entropy_cap: float = 0.5
    glance_barrier_coef: float = 0.02
    b_start: float = 0.25
    b_ramp: float = 0.5
    reg_b_ref: float = 0.0
    reg_final: float = 1.0
    sigma_final: float = 0.0
    mixture_temp_final: float | None = None
    adv_norm: bool = True

    def __post_init__(self):
        _check(self.rollout in ROLLOUTS, f"rollout: unknown rollout {self.rollout!r}; use one of {', '.join(ROLLOUTS)}")
        _check(_is_int(self.stream_steps) and self.stream_steps >= 0,
               f"stream_steps: must be an integer >= 0 (0: automatic), got {self.stream_steps!r}")
        _check(_is_int(self.epochs) and self.epochs >= 1, f"epochs: must be an integer >= 1, got {self.epochs!r}")
        _check(_is_int(self.episodes) and self.episodes >= 1,
               f"episodes: must be an integer >= 1, got {self.episodes!r}")
        _check(_is_int(self.batch_size) and 1 <= self.batch_size <= PARALLEL_EPISODES_LIMIT,
               f"batch_size: must be an integer in 1..{PARALLEL_EPISODES_LIMIT:,}, got {self.batch_size!r}")
        _check(self.episodes % self.batch_size == 0,
               f"episodes ({self.episodes}) must be a multiple of batch_size ({self.batch_size})")
        for name in ("lr", "sigma_lr", "max_grad_norm"):
            v = getattr(self, name)
            _check(_is_num(v) and v > 0, f"{name}: must be > 0, got {v!r}")
        _check(_is_num(self.gamma) and 0 < self.gamma <= 1, f"gamma: must lie in (0, 1], got {self.gamma!r}")
        _check(_is_num(self.lr_final) and 0 <= self.lr_final <= 1,
               f"lr_final: the final fraction of the learning rate must lie in [0, 1], got {self.lr_final!r}")
        _check(isinstance(self.policy_trunk_grad, bool), "policy_trunk_grad: must be true or false")
        _check(_is_num(self.b_start) and 0 <= self.b_start < 1,
               f"b_start: the curriculum's first b must lie in [0, 1) (0: no curriculum), got {self.b_start!r}")
        _check(_is_num(self.b_ramp) and 0 < self.b_ramp <= 1,
               f"b_ramp: the fraction of epochs the b curriculum ramps over must lie in (0, 1], got {self.b_ramp!r}")
        _check(_is_num(self.reg_b_ref) and 0 <= self.reg_b_ref <= 1,
               f"reg_b_ref: the b below which the decision regularizers shrink must lie in [0, 1] (0: never), "
               f"got {self.reg_b_ref!r}")
        _check(isinstance(self.adv_norm, bool), "adv_norm: must be true or false")
        _check(_is_num(self.reg_final) and 0 <= self.reg_final <= 1,
               f"reg_final: the exploration bonuses' final fraction must lie in [0, 1] (1: constant), "
               f"got {self.reg_final!r}")
        _check(_is_num(self.sigma_final) and self.sigma_final >= 0,
               f"sigma_final: the glance std's final cap must be >= 0 (0: no cap), got {self.sigma_final!r}")
        _check(self.mixture_temp_final is None or _is_num(self.mixture_temp_final) and 0 < self.mixture_temp_final <= 1,
               f"mixture_temp_final: the component choice's final temperature must lie in (0, 1] (1: none), "
               f"got {self.mixture_temp_final!r}")
        for name in ("value_coef", "cls_coef", "entropy_coef", "barrier_coef", "glance_entropy_coef",
                     "glance_barrier_coef"):
            _check(_is_num(getattr(self, name)) and getattr(self, name) >= 0, f"{name}: must be >= 0")
        _check(_is_num(self.glance_entropy_cap) and self.glance_entropy_cap > 0,
               f"glance_entropy_cap: must be > 0, got {self.glance_entropy_cap!r}")
        for name in ("eval_episodes", "final_eval_episodes"):
            _check(_is_int(getattr(self, name)) and getattr(self, name) >= 1, f"{name}: must be an integer >= 1")

    @property
    def updates_per_epoch(self) -> int:
        return self.episodes // self.batch_size

    def steps_of_stream(self, horizon: int) -> int:
        return self.stream_steps or 4 * (horizon + 1)


# TrainConfig.mixture_temp_final's default where the env shifts the object at random (the mesh sets'
# default) and the glance is a mixture: on a held-out set of 12 YCB objects it took the deterministic
# dynamic LSTM from 80.1 % / 3.71 glances to 92.6 % / 2.67 (5 seeds; docs/ycb.md "The anneal on a
# held-out set"); elsewhere 1 (no temperature: on the composite set it made the sampled policy worse).
MESH_MIXTURE_TEMP = 0.1


@dataclasses.dataclass(frozen=True)
class Config:
    """One training run (or `seeds` runs with seeds seed, seed+1, ... trained together under vmap)."""

    env: EnvConfig = EnvConfig()
    model: ModelConfig = ModelConfig()
    pretrain: PretrainConfig = PretrainConfig()
    train: TrainConfig = TrainConfig()
    seed: int = 0
    seeds: int = 1
    checkpoint_every: int = 10

    def __post_init__(self):
        for name, cls in (("env", EnvConfig), ("model", ModelConfig), ("pretrain", PretrainConfig),
                          ("train", TrainConfig)):
            _check(isinstance(getattr(self, name), cls), f"{name}: must be a {cls.__name__}")
        if self.train.rollout == "stream":
            _check(self.env.min_glances >= 1 or self.env.fixed_n >= 1,
                   "rollout stream: needs every episode to start with a forced glance (min_glances >= 1)")
            _check(self.train.stream_steps == 0 or self.train.stream_steps > self.env.horizon,
                   f"stream_steps: must exceed the horizon ({self.env.horizon}) or be 0 (automatic), "
                   f"got {self.train.stream_steps}")
        _check(_is_int(self.seed) and self.seed >= 0, f"seed: must be an integer >= 0, got {self.seed!r}")
        _check(_is_int(self.seeds) and self.seeds >= 1, f"seeds: must be an integer >= 1, got {self.seeds!r}")
        _check(self.seeds * self.train.batch_size <= PARALLEL_EPISODES_LIMIT,
               f"seeds x batch_size: {self.seeds} x {self.train.batch_size} episodes in one vmapped update "
               f"exceed {PARALLEL_EPISODES_LIMIT:,}")
        _check(_is_int(self.checkpoint_every) and self.checkpoint_every >= 1, "checkpoint_every: must be >= 1")
        _check(self.train.sigma_final == 0 or self.model.sigma_min < self.train.sigma_final < math.exp(self.model.init_log_sigma),
               f"sigma_final: {self.train.sigma_final} must lie between sigma_min ({self.model.sigma_min}) and the "
               f"initial sigma exp(init_log_sigma) = {math.exp(self.model.init_log_sigma):.3f}")
        _check(not (self.train.sigma_final and self.model.state_sigma),
               "sigma_final: caps the shared glance std, which state_sigma's head can raise 8-fold; not with state_sigma")
        if self.train.mixture_temp_final is None:   # the default: MESH_MIXTURE_TEMP where the object moves
            temp = MESH_MIXTURE_TEMP if self.env.random_shift and self.model.glance_grid > 0 else 1.0
            object.__setattr__(self, "train", dataclasses.replace(self.train, mixture_temp_final=temp))
        _check(self.train.mixture_temp_final == 1 or self.model.glance_grid > 0,
               "mixture_temp_final: needs a mixture glance (glance_grid > 0)")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "Config":
        """A saved config. A field it lacks was added after it was written: it takes the value that
        reproduces what that older hapticjax did (LEGACY_DEFAULTS), not today's default, so an old
        run is never mistaken for one with the current options."""
        if not isinstance(d, dict):
            raise ConfigError("config: expected a JSON object")
        parts = {"env": EnvConfig, "model": ModelConfig, "pretrain": PretrainConfig, "train": TrainConfig}
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            if key in parts:
                if isinstance(value, dict):
                    value = {**LEGACY_DEFAULTS.get(key, {}), **value}
                kwargs[key] = _build(parts[key], value, key)
            elif key in ("seed", "seeds", "checkpoint_every"):
                kwargs[key] = value
            else:
                raise ConfigError(f"config: unknown field {key!r}")
        return cls(**kwargs)

    @classmethod
    def from_json(cls, text: str) -> "Config":
        try:
            return cls.from_dict(json.loads(text))
        except json.JSONDecodeError as e:
            raise ConfigError(f"config: not valid JSON ({e.msg}, line {e.lineno})") from None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "Config":
        return cls.from_json(Path(path).read_text())


# Fields added to TrainConfig after runs were saved without them, and the behaviour of those runs:
# constant learning rates, the policy gradient into the trunk, no decision log-barrier.
LEGACY_DEFAULTS = {"train": {"lr_final": 1.0, "policy_trunk_grad": True, "barrier_coef": 0.0,
                             "glance_barrier_coef": 0.0, "b_start": 0.0, "reg_b_ref": 0.0,
                             "reg_final": 1.0, "adv_norm": False, "mixture_temp_final": 1.0},
                   "env": {"obs_noise_pos": 0.0, "obs_noise_rot": 0.0, "random_shift": False},
                   "model": {"glance_grid": 0}}


def _build(cls, value, where: str):
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a JSON object")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(value) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown field {unknown[0]!r}")
    return cls(**value)


def changed_default_hint(old: dict, new: dict) -> str:
    """A sentence for a stored config (`old`, Config.to_dict form) that differs from `new` because a
    default changed since it was written (mixture_temp_final: MESH_MIXTURE_TEMP for shifted sets since
    2026-12-21), else ""."""
    def temp(d):
        train = d.get("train") if isinstance(d, dict) else None
        return train.get("mixture_temp_final") if isinstance(train, dict) else None

    if temp(old) == 1 and temp(new) == MESH_MIXTURE_TEMP:
        return (f"; mixture_temp_final's default under a random shift became {MESH_MIXTURE_TEMP} on 2026-12-21 "
                "(docs/ycb.md): pass --mixture-temp-final 1 for a run made before")
    return ""


# Flat option names (as the CLI spells them) -> (part, field).
FLAT_FIELDS = {
    "seq": ("model", "seq"), "objects": ("env", "objects"), "grid": ("env", "grid"), "b": ("env", "b"),
    "n_max": ("env", "n_max"), "fixed_n": ("env", "fixed_n"), "pose_noise": ("env", "pose_noise"),
    "object_offset": ("env", "object_offset"), "epochs": ("train", "epochs"),
    "episodes": ("train", "episodes"), "batch_size": ("train", "batch_size"), "lr": ("train", "lr"),
    "gamma": ("train", "gamma"), "min_glances": ("env", "min_glances"), "pretrain_sequences": ("pretrain", "sequences_per_object"),
    "pretrain_max_len": ("pretrain", "max_len"),
    "pretrain_epochs": ("pretrain", "epochs"), "seed": (None, "seed"), "seeds": (None, "seeds"),
    "checkpoint_every": (None, "checkpoint_every"), "rollout": ("train", "rollout"),
    "stream_steps": ("train", "stream_steps"), "lr_final": ("train", "lr_final"),
    "policy_trunk_grad": ("train", "policy_trunk_grad"), "entropy_coef": ("train", "entropy_coef"),
    "barrier_coef": ("train", "barrier_coef"), "glance_entropy_coef": ("train", "glance_entropy_coef"),
    "glance_entropy_cap": ("train", "glance_entropy_cap"),
    "sigma_min": ("model", "sigma_min"), "state_sigma": ("model", "state_sigma"),
    "glance_grid": ("model", "glance_grid"), "glance_barrier_coef": ("train", "glance_barrier_coef"),
    "b_start": ("train", "b_start"), "b_ramp": ("train", "b_ramp"), "reg_b_ref": ("train", "reg_b_ref"),
    "reg_final": ("train", "reg_final"), "sigma_final": ("train", "sigma_final"), "mixture_temp_final": ("train", "mixture_temp_final"), "adv_norm": ("train", "adv_norm"),
    "obs_noise_pos": ("env", "obs_noise_pos"), "obs_noise_rot": ("env", "obs_noise_rot"),
    "random_shift": ("env", "random_shift"),
    "eval_episodes": ("train", "eval_episodes"), "final_eval_episodes": ("train", "final_eval_episodes"),
}


# Named settings of the learner (flat options), under the explicit ones. "paper": the paper's literal
# method, every deviation of docs/method.md undone (STOP allowed before the first glance, no decision
# entropy or log-barrier bonus, constant learning rates, the policy gradient into the trunk, one
# Gaussian glance, no b curriculum). "default": this package's defaults.
PRESETS = {
    "default": {},
    "paper": dict(min_glances=0, entropy_coef=0.0, barrier_coef=0.0, lr_final=1.0, policy_trunk_grad=True,
                  glance_grid=0, glance_barrier_coef=0.0, b_start=0.0, reg_b_ref=0.0,
                  reg_final=1.0, adv_norm=False, rollout="episodes", mixture_temp_final=1.0),
}


def make_config(preset: str | None = None, **flat) -> Config:
    """Build a Config from flat CLI-style options (None means 'default') over a PRESETS entry (None:
    "default"); unknown names raise ConfigError."""
    if preset is not None and preset not in PRESETS:
        raise ConfigError(f"preset: unknown preset {preset!r}; use one of {', '.join(PRESETS)}")
    flat = {**PRESETS[preset or "default"], **{k: v for k, v in flat.items() if v is not None}}
    parts: dict[str, dict] = {"env": {}, "model": {}, "pretrain": {}, "train": {}}
    top: dict[str, Any] = {}
    for name, value in flat.items():
        if name not in FLAT_FIELDS:
            raise ConfigError(f"unknown option {name!r}")
        if value is None:
            continue
        part, field = FLAT_FIELDS[name]
        (top if part is None else parts[part])[field] = value
    return Config(env=EnvConfig(**parts["env"]), model=ModelConfig(**parts["model"]),
                  pretrain=PretrainConfig(**parts["pretrain"]), train=TrainConfig(**parts["train"]), **top)
