"""A Gymnasium adapter of the env: numpy in, numpy out, for code written against gymnasium.Env.

    env = hapticjax.gym.HapticExplorationEnv(objects="composite", grid=61)     # or
    env = gymnasium.make("hapticjax/HapticExploration-v0", grid=61)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

One episode at a time on top of `api.HapticEnv` (its reset and step jitted once per adapter): the spaces
are its spaces as `gymnasium.spaces` (action Dict(decision Discrete(2), glance Box [-1, 1]^d, label
Discrete(K)); observation Dict(pressure Box [0, 1]^{16x16}, pose Box [7])). Episodes always terminate
(N_max forces STOP), `truncated` is always False. `reset(options={"object_index": k})` picks the object.
Randomness: the JAX key of an episode is drawn from `self.np_random`, so `reset(seed=s)` makes the episode
(object, noise) reproducible. `render_mode="rgb_array"` renders the last pressure image.

gymnasium is an optional dependency: `pip install 'hapticjax[gym]'`.
"""

from __future__ import annotations

try:
    import gymnasium
    from gymnasium import spaces
except ImportError:  # pragma: no cover - exercised in a subprocess by the tests
    raise ImportError("hapticjax.gym needs gymnasium: pip install 'hapticjax[gym]' (or gymnasium==1.4.0)") from None

import jax
import jax.numpy as jnp
import numpy as np

from hapticjax import api

ENV_ID = "hapticjax/HapticExploration-v0"
RENDER_SCALE = 8   # screen pixels per taxel


def to_gymnasium(space) -> spaces.Space:
    """The gymnasium.spaces twin of an api space (Discrete, Box, Dict), same bounds and dtypes."""
    if isinstance(space, api.Discrete):
        return spaces.Discrete(space.n)
    if isinstance(space, api.Box):
        dtype = np.dtype(space.dtype)
        return spaces.Box(space.low.astype(dtype), space.high.astype(dtype), space.shape, dtype)
    if isinstance(space, api.Dict):
        return spaces.Dict({name: to_gymnasium(s) for name, s in space.spaces.items()})
    raise TypeError(f"no gymnasium space for {type(space).__name__}")


class HapticExplorationEnv(gymnasium.Env):
    """The active tactile exploration task as a gymnasium.Env. `objects`, `grid` and `env_options` (b,
    n_max, fixed_n, min_glances, r_correct, r_wrong, pose_noise, object_offset) are those of
    `hapticjax.make`; `env` uses a HapticEnv already made instead. Info after every step: glanced,
    stopped, forced, decision, correct, glances (python scalars)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, objects: str = "composite", grid: int = 61, *, render_mode: str | None = None,
                 progress: bool = True, env: api.HapticEnv | None = None, **env_options):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: {render_mode!r} is not one of {self.metadata['render_modes']}")
        self.env = env if env is not None else api.make(objects, grid, progress=progress, **env_options)
        self.params = self.env.default_params
        self.render_mode = render_mode
        self.action_space = to_gymnasium(self.env.action_space(self.params))
        self.observation_space = to_gymnasium(self.env.observation_space(self.params))
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step)
        self._key = self._state = self._obs = None

    @staticmethod
    def _numpy_obs(obs) -> dict:
        return {"pressure": np.asarray(obs.pressure, np.float32), "pose": np.asarray(obs.pose, np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        k = options.pop("object_index", None)
        if options:
            raise ValueError(f"reset: unknown option {sorted(options)[0]!r}; the only option is 'object_index'")
        if k is not None and not (isinstance(k, (int, np.integer)) and 0 <= k < self.env.num_objects):
            raise ValueError(f"reset: object_index must be an integer in 0..{self.env.num_objects - 1}, got {k!r}")
        self._key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        self._key, k_reset = jax.random.split(self._key)
        obs, self._state = (self._reset(k_reset, self.params) if k is None
                            else self._reset(k_reset, self.params, jnp.int32(k)))
        self._obs = self._numpy_obs(obs)
        return self._obs, {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("step before reset: call reset() first")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in the action space {self.action_space}")
        self._key, k_step = jax.random.split(self._key)
        act = api.Action(decision=jnp.asarray(action["decision"], jnp.int32),
                         glance=jnp.asarray(action["glance"], jnp.float32),
                         label=jnp.asarray(action["label"], jnp.int32))
        obs, self._state, reward, done, info = self._step(k_step, self._state, act, self.params)
        self._obs = self._numpy_obs(obs)
        info = {name: np.asarray(v).item() for name, v in info.items()}
        return self._obs, float(reward), bool(done), False, info

    def render(self):
        """rgb_array: the last pressure image, grey (white = full pressure), RENDER_SCALE px per taxel."""
        if self.render_mode != "rgb_array" or self._obs is None:
            return None
        grey = np.round(255 * np.clip(self._obs["pressure"], 0.0, 1.0)).astype(np.uint8)
        grey = np.kron(grey, np.ones((RENDER_SCALE, RENDER_SCALE), np.uint8))
        return np.repeat(grey[..., None], 3, axis=-1)


if ENV_ID not in gymnasium.registry:
    gymnasium.register(ENV_ID, entry_point="hapticjax.gym:HapticExplorationEnv")
