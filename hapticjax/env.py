"""The exploration task as pure functions on a GlanceTable (paper Sec. III-A, Eqs. 1-2).

gymnax style: `reset(key, params, table)` and `step(key, state, action, params, table)` hold no state of
their own, so thousands of episodes vmap and the glance loop is a `lax.scan`. Everything a sweep varies
(b, N_max, fixed N, noise levels) sits in `EnvParams` as traced arrays; only the scan length is static.

An episode: decision points t = 0, 1, ... with t glances taken so far. GLANCE at a_g costs p and returns
the table entry (pressure, final sensor pose) at the nearest grid cell; STOP classifies with the label in
the action and pays r_c. With t = N_max glances taken the decision is forced to STOP (the episode
classifies instead of glancing again); in fixed-N mode it is forced to GLANCE for t < N and to STOP at
t = N; and it is forced to GLANCE while t < min_glances (1 by default, see EnvConfig). A finished episode ignores further steps (reward 0), which is how padded scan steps are masked.

Robustness options (both 0 by default): `pose_noise` adds Gaussian noise (std, in the physical unit of
each glance parameter) to the executed glance; `object_offset` shifts the object uniformly in
[-o, o] per episode along the positional glance parameters (x, y). The observed pose is the sensor's
real final pose in the world frame, i.e. it reflects both.

The authors' noise model (on by default for mesh sets, off for the composite and HAM sets; docs/ycb.md):
`obs_pos_noise` / `obs_rot_noise` perturb only the *observed* pad pose, never the pressure or the cell
read: its position by N(0, obs_pos_noise) per axis (m) and its orientation by a rotation of angle
N(0, obs_rot_noise) (rad) about an axis drawn uniformly on the sphere, composed on the right
(q_obs = q dq, in the pad's frame). `random_shift` shifts the object by a random whole number of cells
per episode along x and y, drawn so that the cells where the object presses the pad at all
(`GlanceTable.footprint`) stay on the grid: a glance at cell i reads cell i - shift (clamped to the
grid) and its observed position moves by (i - cell read) cells, i.e. by the shift where no clamp
applies. It is a shift of the recorded table, not a new simulation: one object on a flat table is
translation invariant over the area.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from hapticjax.config import EnvConfig
from hapticjax.table import GlanceTable, footprint_of, grid_index, lookup_index

GLANCE = 0
STOP = 1


@flax.struct.dataclass
class EnvParams:
    b: jax.Array
    n_max: jax.Array
    fixed_n: jax.Array          # 0: dynamic task
    min_glances: jax.Array      # GLANCE is forced before this many glances
    r_correct: jax.Array
    r_wrong: jax.Array
    pose_noise: jax.Array
    object_offset: jax.Array
    obs_pos_noise: jax.Array    # m, std per axis of the observed pad position
    obs_rot_noise: jax.Array    # rad, std of the observed pad orientation's rotation angle
    random_shift: jax.Array     # bool, the per-episode random cell shift of the object

    @property
    def penalty(self) -> jax.Array:
        """Eq. 2: p = -(2 r_c+ / N_max) b, so a correct answer after N_max glances beats a wrong one."""
        return -(2.0 * self.r_correct / self.n_max) * self.b


def make_params(config: EnvConfig, b=None) -> EnvParams:
    """EnvParams from the static config; `b` (possibly traced) overrides config.b."""
    f32 = lambda v: jnp.asarray(v, jnp.float32)
    return EnvParams(
        b=f32(config.b if b is None else b), n_max=jnp.asarray(config.n_max, jnp.int32),
        fixed_n=jnp.asarray(config.fixed_n, jnp.int32), min_glances=jnp.asarray(config.min_glances, jnp.int32),
        r_correct=f32(config.r_correct),
        r_wrong=f32(config.r_wrong), pose_noise=f32(config.pose_noise), object_offset=f32(config.object_offset),
        obs_pos_noise=f32(config.obs_noise_pos), obs_rot_noise=f32(config.obs_noise_rot * jnp.pi / 180.0),
        random_shift=jnp.asarray(config.random_shift, bool))


@flax.struct.dataclass
class EnvState:
    object_index: jax.Array     # int32, the object of this episode
    glances: jax.Array          # int32, glances taken so far
    done: jax.Array             # bool, classified
    correct: jax.Array          # bool, the final classification was right (False until done)
    offset: jax.Array           # [d] float32 object shift in physical units
    shift: jax.Array            # [d] int32 object shift in grid cells (random_shift; 0 on other axes)


@flax.struct.dataclass
class Action:
    decision: jax.Array         # int32 GLANCE / STOP (overridden where the decision is forced)
    glance: jax.Array           # [d] float32 in [-1, 1] (clipped by the table lookup)
    label: jax.Array            # int32 predicted class, used on STOP


@flax.struct.dataclass
class Observation:
    pressure: jax.Array         # [16, 16]
    pose: jax.Array             # [7] position (m) + quaternion (w, x, y, z)


def _positional_mask(table: GlanceTable) -> jax.Array:
    return jnp.asarray([n in ("x", "y") for n in table.param_names], jnp.float32)


def empty_observation(table: GlanceTable) -> Observation:
    return Observation(jnp.zeros(table.pressure.shape[-2:], jnp.float32), jnp.zeros(table.pose.shape[-1:], jnp.float32))


def reset(key: jax.Array, params: EnvParams, table: GlanceTable, object_index=None) -> tuple[Observation, EnvState]:
    """Draw the object uniformly (unless given) and its offset; no glance yet (the model starts from g0)."""
    k_obj, k_off = jax.random.split(key)
    if object_index is None:
        object_index = jax.random.randint(k_obj, (), 0, table.num_objects)
    d = table.lo.shape[0]
    offset = jax.random.uniform(k_off, (d,), minval=-1.0, maxval=1.0) * params.object_offset * _positional_mask(table)
    object_index = jnp.asarray(object_index, jnp.int32)
    state = EnvState(object_index=object_index, glances=jnp.zeros((), jnp.int32),
                     done=jnp.zeros((), bool), correct=jnp.zeros((), bool), offset=offset,
                     shift=random_shift(jax.random.fold_in(key, 1), params, table, object_index))
    return empty_observation(table), state


def random_shift(key: jax.Array, params: EnvParams, table: GlanceTable, object_index) -> jax.Array:
    """[d] int32 cell shift of one episode: uniform over the whole numbers that keep the object's
    footprint on the grid, per x and y axis (the authors' randint(-x0, G - 1 - x1)); 0 when
    `params.random_shift` is off and on every other axis."""
    fp = (table.footprint if table.footprint is not None else footprint_of(table.pressure))[object_index]
    cells = jnp.asarray(table.cells, jnp.int32)
    drawn = jax.random.randint(key, (fp.shape[0],), -fp[:, 0], cells - fp[:, 1])   # maxval exclusive
    return jnp.where(params.random_shift & (_positional_mask(table) > 0), drawn, 0).astype(jnp.int32)


def observation_noise(key: jax.Array, pose: jax.Array, params: EnvParams) -> jax.Array:
    """The observed pose [7]: position + N(0, obs_pos_noise) per axis; orientation q dq, dq a rotation
    by N(0, obs_rot_noise) about a uniformly random axis (the env's docstring)."""
    k_pos, k_axis, k_angle = jax.random.split(key, 3)
    pos = pose[:3] + params.obs_pos_noise * jax.random.normal(k_pos, (3,), pose.dtype)
    axis = jax.random.normal(k_axis, (3,), pose.dtype)
    axis = axis / jnp.maximum(jnp.linalg.norm(axis), 1e-12)
    half = 0.5 * params.obs_rot_noise * jax.random.normal(k_angle, (), pose.dtype)
    dq = jnp.concatenate([jnp.cos(half)[None], jnp.sin(half) * axis])
    return jnp.concatenate([pos, quat_mul(pose[3:], dq)])


def quat_mul(q: jax.Array, r: jax.Array) -> jax.Array:
    """Hamilton product q r of quaternions (w, x, y, z)."""
    w1, x1, y1, z1 = q
    w2, x2, y2, z2 = r
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def forced_decision(state: EnvState, params: EnvParams) -> tuple[jax.Array, jax.Array]:
    """(is_forced, forced value): STOP once N_max (or the fixed N) glances are taken, GLANCE before N in
    fixed-N mode and before `min_glances`. A forced decision is not the policy's choice and carries no log-probability."""
    fixed = params.fixed_n > 0
    must_stop = (state.glances >= params.n_max) | (fixed & (state.glances >= params.fixed_n))
    must_glance = (fixed | (state.glances < params.min_glances)) & ~must_stop
    return must_stop | must_glance, jnp.where(must_stop, STOP, GLANCE).astype(jnp.int32)


def glance_observation(key: jax.Array, state: EnvState, glance: jax.Array, params: EnvParams,
                       table: GlanceTable) -> Observation:
    """The table entry for a commanded glance, after pose noise, the object offset, the cell shift and
    the observation noise (module docstring)."""
    span = table.hi - table.lo
    commanded = table.lo + (jnp.clip(glance, -1.0, 1.0) + 1.0) / 2.0 * span
    executed = commanded + params.pose_noise * jax.random.normal(key, commanded.shape)
    relative = executed - state.offset
    index = grid_index(table, 2.0 * (relative - table.lo) / span - 1.0)
    cells = jnp.asarray(table.cells, jnp.int32)
    read = jnp.clip(index - state.shift, 0, cells - 1)
    pressure, pose = lookup_index(table, state.object_index, read)
    # The pose is in the object frame of the table; shift its position by the object's offset (the
    # continuous one and the cells between the commanded cell and the one read).
    pitch = span / jnp.maximum(cells - 1, 1).astype(span.dtype)
    moved = state.offset + (index - read).astype(span.dtype) * pitch
    shift = jnp.zeros_like(pose)
    for i, name in enumerate(table.param_names):
        if name in ("x", "y"):
            shift = shift.at[("x", "y").index(name)].set(moved[i])
    return Observation(pressure, observation_noise(jax.random.fold_in(key, 1), pose + shift, params))


def step(key: jax.Array, state: EnvState, action: Action, params: EnvParams, table: GlanceTable):
    """One decision: returns (observation, state, reward, done, info). No-op (reward 0) once done."""
    forced, forced_value = forced_decision(state, params)
    decision = jnp.where(forced, forced_value, action.decision)
    active = ~state.done
    stop = active & (decision == STOP)
    glance = active & (decision == GLANCE)
    correct = action.label == state.object_index
    r_c = jnp.where(correct, params.r_correct, params.r_wrong)
    reward = jnp.where(stop, r_c, jnp.where(glance, params.penalty, 0.0)).astype(jnp.float32)
    obs = glance_observation(key, state, action.glance, params, table)
    new_state = state.replace(glances=state.glances + glance.astype(jnp.int32), done=state.done | stop,
                              correct=jnp.where(stop, correct, state.correct))
    info = {"glanced": glance, "stopped": stop, "forced": forced, "decision": decision}
    return obs, new_state, reward, new_state.done, info
