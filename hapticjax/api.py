"""The env as a library: `make(...)` binds the pure env (env.py) to a glance table, gymnax style.

    env = hapticjax.make("composite", grid=61, b=0.25)        # the table is loaded from the cache or built
    obs, state = env.reset(key, env.default_params)
    obs, state, reward, done, info = env.step(key, state, action, env.default_params)

`HapticEnv` holds no episode state: `reset` and `step` are pure functions of their arguments (the table is
closed over, which JAX passes to compiled code as an argument, not a constant), so they jit, vmap over keys,
states and actions, and scan. Everything a sweep varies (b, N_max, fixed N, noise) is in `EnvParams`, a
pytree of arrays; the spaces and `max_decisions` read it concretely, outside jit.

The hybrid action is `Action(decision, glance, label)` (or a dict with those keys, as `action_space.sample`
returns): decision GLANCE = 0 or STOP = 1; glance position in [-1, 1]^d (d = 2, scaled to the table's
physical range, e.g. x, y in [-0.15, 0.15] m for the composite set); label in 0..K-1, read on STOP. The
observation is `Observation(pressure [16, 16] in [0, 1], pose [7])`: what the pad felt on this step's glance
and its final pose (position in m, unit quaternion w, x, y, z). A step that does not glance (STOP, or any
step of a finished episode) observes the empty observation (zeros), as `reset` does: no glance, nothing
felt. Episodes always terminate (N_max forces STOP); there is no truncation. `AutoReset` starts a new
episode when one finishes. Only env.py and table.py are used: nothing here knows about training.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hapticjax import env as env_lib
from hapticjax.config import ConfigError, EnvConfig
from hapticjax.env import GLANCE, STOP, Action, EnvParams, EnvState, Observation
from hapticjax.table import GlanceTable, load_or_build_table

__all__ = ["make", "HapticEnv", "AutoReset", "Action", "Observation", "EnvParams", "EnvState", "GLANCE", "STOP",
           "Discrete", "Box", "Dict", "ENV_OPTIONS"]

# The EnvConfig fields `make` takes as keyword options (objects and grid are its own arguments).
ENV_OPTIONS = tuple(f.name for f in dataclasses.fields(EnvConfig) if f.name not in ("objects", "grid"))


# ------------------------------------------------------------------------------------------ spaces
# gymnax-style space descriptions: shapes, dtypes and bounds, `sample(key)` and `contains(x)` in JAX.
# hapticjax.gym turns them into gymnasium.spaces, so the bounds are defined once, here.


@dataclasses.dataclass(frozen=True, eq=False)
class Discrete:
    """Integers 0..n-1 (int32, scalar)."""

    n: int
    shape: tuple = ()
    dtype: type = jnp.int32

    def sample(self, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, self.shape, 0, self.n, dtype=self.dtype)

    def contains(self, x) -> jax.Array:
        x = jnp.asarray(x)
        return (x.shape == self.shape) & jnp.issubdtype(x.dtype, jnp.integer) & jnp.all((x >= 0) & (x < self.n))


@dataclasses.dataclass(frozen=True, eq=False)
class Box:
    """Arrays of `shape` and `dtype` with low <= x <= high elementwise (low, high: numpy, broadcast to shape)."""

    low: np.ndarray
    high: np.ndarray
    shape: tuple
    dtype: type = jnp.float32

    def __post_init__(self):
        object.__setattr__(self, "low", np.broadcast_to(np.asarray(self.low, self.dtype), self.shape).copy())
        object.__setattr__(self, "high", np.broadcast_to(np.asarray(self.high, self.dtype), self.shape).copy())

    def sample(self, key: jax.Array) -> jax.Array:
        return jax.random.uniform(key, self.shape, self.dtype, self.low, self.high)

    def contains(self, x) -> jax.Array:
        x = jnp.asarray(x)
        return (x.shape == self.shape) & jnp.all((x >= self.low) & (x <= self.high))


@dataclasses.dataclass(frozen=True, eq=False)
class Dict:
    """A named tuple of spaces; samples are dicts, `contains` also reads attributes (an Observation)."""

    spaces: dict

    def sample(self, key: jax.Array) -> dict:
        keys = jax.random.split(key, len(self.spaces))
        return {name: space.sample(k) for (name, space), k in zip(self.spaces.items(), keys)}

    def contains(self, x) -> jax.Array:
        get = (lambda n: x[n]) if isinstance(x, Mapping) else (lambda n: getattr(x, n))
        ok = jnp.asarray(True)
        for name, space in self.spaces.items():
            ok = ok & space.contains(get(name))
        return ok


# ------------------------------------------------------------------------------------------ env


def as_action(action) -> Action:
    """An env.Action from an Action or a mapping with keys decision, glance, label (dtypes made exact)."""
    if isinstance(action, Mapping):
        action = Action(decision=action["decision"], glance=action["glance"], label=action["label"])
    return Action(decision=jnp.asarray(action.decision, jnp.int32), glance=jnp.asarray(action.glance, jnp.float32),
                  label=jnp.asarray(action.label, jnp.int32))


class HapticEnv:
    """The active tactile exploration task on one glance table (build it with `make`).

    `reset(key, params=None, object_index=None) -> (obs, state)` draws the object uniformly (or takes
    `object_index`) and returns the empty observation. `step(key, state, action, params=None) ->
    (obs, state, reward, done, info)`: GLANCE pays the penalty p = -(2 r_c / N_max) b and observes the
    table entry at the glance; STOP pays r_correct or r_wrong for the label and ends the episode. Forced
    decisions (GLANCE before `min_glances`, STOP at N_max, fixed-N mode) override the action's decision.
    A finished episode ignores further steps (reward 0, done stays True). `info` (arrays, the same keys
    every step): glanced, stopped, forced, decision (the executed one), correct (this step classified
    correctly), glances (taken so far in the episode). `params=None` means `default_params`.
    """

    def __init__(self, table: GlanceTable, config: EnvConfig = EnvConfig()):
        if not isinstance(config, EnvConfig):
            raise ConfigError("config: must be an EnvConfig")
        self.table = table
        self.config = config
        pose = np.asarray(table.pose).reshape(-1, table.pose.shape[-1])
        self._pose_range = (pose.min(axis=0), pose.max(axis=0))

    def __repr__(self) -> str:
        return (f"HapticEnv(objects={self.config.objects!r}, grid={self.table.grid}, K={self.num_objects}, "
                f"glance={self.param_names})")

    # --- what the task is
    @property
    def name(self) -> str:
        return f"hapticjax-{self.config.objects}"

    @property
    def default_params(self) -> EnvParams:
        """EnvParams of the EnvConfig this env was made with (env.make_params)."""
        return env_lib.make_params(self.config)

    @property
    def num_objects(self) -> int:
        """K: the classes a STOP label chooses from."""
        return self.table.num_objects

    @property
    def num_decisions(self) -> int:
        return 2

    @property
    def glance_dim(self) -> int:
        return int(self.table.lo.shape[0])

    @property
    def object_names(self) -> tuple:
        return self.table.object_names

    @property
    def param_names(self) -> tuple:
        """The glance parameters, in the order of the glance vector (x, y; HAM: x, phi)."""
        return self.table.param_names

    def max_decisions(self, params: EnvParams | None = None) -> int:
        """The most steps an episode can take: horizon (N_max, or the fixed N) glances + one STOP."""
        if params is None:
            return self.config.horizon + 1
        fixed = int(params.fixed_n)
        return (fixed if fixed > 0 else int(params.n_max)) + 1

    def glance_action(self, physical) -> jax.Array:
        """The glance vector in [-1, 1]^d of physical glance parameters (m, rad) [..., d]."""
        lo, hi = self.table.lo, self.table.hi
        return 2.0 * (jnp.asarray(physical, jnp.float32) - lo) / (hi - lo) - 1.0

    # --- spaces
    def action_space(self, params: EnvParams | None = None) -> Dict:
        return Dict({"decision": Discrete(2), "glance": Box(-1.0, 1.0, (self.glance_dim,), jnp.float32),
                     "label": Discrete(self.num_objects)})

    def observation_space(self, params: EnvParams | None = None) -> Dict:
        """pressure in [0, 1]; pose bounds: the table's range, widened by params.object_offset on the
        positional axes and made to hold the empty observation (zeros). Needs concrete params (None:
        the config's, usable anywhere)."""
        c = self.config   # None: the config's values as Python numbers, so this also runs under jit
        offset, pos_noise, rot_noise, shifted = (
            (c.object_offset, c.obs_noise_pos, np.radians(c.obs_noise_rot), c.random_shift) if params is None else
            (float(params.object_offset), float(params.obs_pos_noise), float(params.obs_rot_noise),
             bool(params.random_shift)))
        lo, hi = self._pose_range
        shift = np.zeros_like(lo)
        if shifted:   # a shifted read lands the pose on the commanded cell: <= one pitch off
            span = np.asarray(self.table.hi) - np.asarray(self.table.lo)
            for i, name in enumerate(self.param_names):
                if name in ("x", "y"):
                    shift[("x", "y").index(name)] += span[i] / max(self.table.cells[i] - 1, 1)
        for i, name in enumerate(("x", "y")):
            if name in self.param_names:
                shift[i] += offset
        # the observation noise (Gaussian): 6 std on the position, 3 std of the angle on the quaternion
        shift[:3] += 6.0 * pos_noise
        shift[3:] += 3.0 * rot_noise
        eps = np.float32(1e-6)
        low = np.minimum(lo - shift, 0.0) - eps
        high = np.maximum(hi + shift, 0.0) + eps
        low[3:], high[3:] = np.maximum(low[3:], -1.0 - eps), np.minimum(high[3:], 1.0 + eps)
        t = self.table.pressure.shape[-1]
        return Dict({"pressure": Box(0.0, 1.0, (t, t), jnp.float32),
                     "pose": Box(low, high, (lo.shape[0],), jnp.float32)})

    # --- the episode
    def reset(self, key: jax.Array, params: EnvParams | None = None,
              object_index=None) -> tuple[Observation, EnvState]:
        params = self.default_params if params is None else params
        return env_lib.reset(key, params, self.table, object_index)

    def step(self, key: jax.Array, state: EnvState, action, params: EnvParams | None = None):
        params = self.default_params if params is None else params
        action = as_action(action)
        obs, new_state, reward, done, info = env_lib.step(key, state, action, params, self.table)
        empty = env_lib.empty_observation(self.table)
        obs = jax.tree.map(lambda o, e: jnp.where(info["glanced"], o, e), obs, empty)
        info = {**info, "correct": info["stopped"] & (action.label == state.object_index),
                "glances": new_state.glances}
        return obs, new_state, reward, done, info


class AutoReset:
    """`env` with auto-reset: a step that finishes an episode returns the NEW episode's first observation
    and state (from `env.reset` with a key split off the step's key), so a vmapped or scanned rollout
    never stops. `done` and `reward` are those of the finished step. `info` gains, every step (the same
    structure every step, so it jits and scans):

      info["final_obs"]    the step's own observation before any reset: the finished episode's final
                           observation where done (here the empty one, since episodes end on STOP),
                           the returned obs elsewhere;
      info["final_state"]  the state before any reset: where done, the finished episode's last state
                           (object_index, glances, correct), the returned state elsewhere.

    Every other attribute (spaces, default_params, table, ...) is the wrapped env's.
    """

    def __init__(self, env):
        self.env = env

    def __getattr__(self, name):
        return getattr(self.env, name)

    def __repr__(self) -> str:
        return f"AutoReset({self.env!r})"

    def reset(self, key: jax.Array, params: EnvParams | None = None, object_index=None):
        return self.env.reset(key, params, object_index)

    def step(self, key: jax.Array, state: EnvState, action, params: EnvParams | None = None):
        k_step, k_reset = jax.random.split(key)
        obs, new_state, reward, done, info = self.env.step(k_step, state, action, params)
        obs_reset, state_reset = self.env.reset(k_reset, params)
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(done, x, y), a, b)
        info = {**info, "final_obs": obs, "final_state": new_state}
        return pick(obs_reset, obs), pick(state_reset, new_state), reward, done, info


def make(objects: str = "composite", grid: int = 61, *, progress: bool = True,
         cache_dir: str | Path | None = None, **env_options) -> HapticEnv:
    """A HapticEnv on the glance table of `objects` ('composite', 'ham' or PATH.json, as the CLI's
    --objects) at `grid` x `grid` cells, loaded from the table cache (HAPTICJAX_CACHE, or `cache_dir`)
    or built with MJX and cached (minutes at grid 61 on a CPU; `progress` shows a bar while building).
    `env_options` are EnvConfig fields: b, n_max, fixed_n, min_glances, r_correct, r_wrong, pose_noise,
    object_offset; they set `default_params`. Bad input raises ConfigError (or table.TableError)."""
    unknown = sorted(set(env_options) - set(ENV_OPTIONS))
    if unknown:
        raise ConfigError(f"unknown env option {unknown[0]!r}; use one of {', '.join(ENV_OPTIONS)}")
    config = EnvConfig(objects=objects, grid=grid, **env_options)
    table = load_or_build_table(config.objects, config.grid, progress=progress,
                                directory=None if cache_dir is None else Path(cache_dir))
    return HapticEnv(table, config)
