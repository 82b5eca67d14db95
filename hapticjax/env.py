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
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from hapticjax.config import EnvConfig
from hapticjax.table import GlanceTable, lookup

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
        r_wrong=f32(config.r_wrong), pose_noise=f32(config.pose_noise), object_offset=f32(config.object_offset))


@flax.struct.dataclass
class EnvState:
    object_index: jax.Array     # int32, the object of this episode
    glances: jax.Array          # int32, glances taken so far
    done: jax.Array             # bool, classified
    correct: jax.Array          # bool, the final classification was right (False until done)
    offset: jax.Array           # [d] float32 object shift in physical units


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
    state = EnvState(object_index=jnp.asarray(object_index, jnp.int32), glances=jnp.zeros((), jnp.int32),
                     done=jnp.zeros((), bool), correct=jnp.zeros((), bool), offset=offset)
    return empty_observation(table), state


def forced_decision(state: EnvState, params: EnvParams) -> tuple[jax.Array, jax.Array]:
    """(is_forced, forced value): STOP once N_max (or the fixed N) glances are taken, GLANCE before N in
    fixed-N mode and before `min_glances`. A forced decision is not the policy's choice and carries no log-probability."""
    fixed = params.fixed_n > 0
    must_stop = (state.glances >= params.n_max) | (fixed & (state.glances >= params.fixed_n))
    must_glance = (fixed | (state.glances < params.min_glances)) & ~must_stop
    return must_stop | must_glance, jnp.where(must_stop, STOP, GLANCE).astype(jnp.int32)


def glance_observation(key: jax.Array, state: EnvState, glance: jax.Array, params: EnvParams,
                       table: GlanceTable) -> Observation:
    """The table entry for a commanded glance, after pose noise and the object offset."""
    span = table.hi - table.lo
    commanded = table.lo + (jnp.clip(glance, -1.0, 1.0) + 1.0) / 2.0 * span
    executed = commanded + params.pose_noise * jax.random.normal(key, commanded.shape)
    relative = executed - state.offset
    pressure, pose = lookup(table, state.object_index, 2.0 * (relative - table.lo) / span - 1.0)
    # The pose is in the object frame of the table; shift its position by the object's offset.
    shift = jnp.zeros_like(pose)
    for i, name in enumerate(table.param_names):
        if name in ("x", "y"):
            shift = shift.at[("x", "y").index(name)].set(state.offset[i])
    return Observation(pressure, pose + shift)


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
