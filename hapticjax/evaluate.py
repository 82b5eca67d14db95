"""Evaluation of a trained policy: deterministic on every object, and the stochastic policy.

Deterministic (argmax decision, mean glance) is what Table III reports. Without noise it is a pure
function of the object, so one episode per object is its exact accuracy and glance count; with pose
noise, an object offset or the mesh sets' observation noise and random shift (EnvConfig.noisy) each
object is run `episodes` times, and the accuracy and glances come with their standard error over
those episodes (`accuracy_se`, `avg_glances_se`: the sample std / sqrt(episodes), reported wherever
an object is run more than once). The stochastic policy is always
sampled `episodes` times per object (default `eval_episodes`; the run's final evaluation uses
`final_eval_episodes`). Everything is one jitted function of (params, key, b), so it
vmaps over seeds like training does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hapticjax import env as env_lib
from hapticjax.config import Config
from hapticjax.networks import HapticModel
from hapticjax.table import GlanceTable
from hapticjax.train import rollout


def _summary(traj, num_objects: int, repeats: int) -> dict:
    stopped = traj.stopped & traj.live
    correct = jnp.sum(stopped & traj.correct, axis=0).astype(jnp.float32)          # [B]
    glances = jnp.sum(traj.live & ~traj.stopped, axis=0).astype(jnp.float32)       # [B]
    reward = jnp.sum(traj.reward * traj.live, axis=0)                              # [B]
    per = lambda x: x.reshape(num_objects, repeats).mean(axis=1)
    se = lambda x: jnp.std(x, ddof=1) / jnp.sqrt(x.shape[0]) if x.shape[0] > 1 else jnp.zeros((), x.dtype)
    out = dict(accuracy=correct.mean(), avg_glances=glances.mean(), avg_reward=reward.mean(),
               per_object_accuracy=per(correct), per_object_glances=per(glances))
    if repeats > 1:   # a random estimate: its standard error (episodes are independent draws)
        out.update(accuracy_se=se(correct), avg_glances_se=se(glances),
                   per_object_accuracy_se=jax.vmap(se)(correct.reshape(num_objects, repeats)))
    return out


def make_evaluate(config: Config, table: GlanceTable, model: HapticModel, episodes: int | None = None):
    """Returns pure `evaluate(params, key, b, table) -> {"deterministic": {...}, "stochastic": {...}}`, each
    with accuracy, avg_glances, avg_reward and per_object_{accuracy,glances} [K]; `bind_table` makes
    the jitted `evaluate(params, key, b)`."""
    k = table.num_objects
    noisy = config.env.noisy
    sto_repeats = config.train.eval_episodes if episodes is None else episodes
    det_repeats = sto_repeats if noisy else 1
    horizon = config.env.horizon

    def run(params, key, env_params, repeats, deterministic, table):
        objects = jnp.repeat(jnp.arange(k, dtype=jnp.int32), repeats)
        traj = rollout(model, params, key, env_params, table, objects.shape[0], horizon,
                       deterministic=deterministic, object_index=objects)
        return _summary(traj, k, repeats)

    def evaluate(params, key, b, table):
        env_params = env_lib.make_params(config.env, b)
        k_det, k_sto = jax.random.split(key)
        return dict(deterministic=run(params, k_det, env_params, det_repeats, True, table),
                    stochastic=run(params, k_sto, env_params, sto_repeats, False, table))

    return evaluate


def to_report(metrics: dict, object_names) -> dict:
    """Host-side JSON-ready form of one seed's `evaluate` output (per_object keyed by object name)."""
    out = {}
    for mode, m in metrics.items():
        out[mode] = dict(
            accuracy=float(m["accuracy"]), avg_glances=float(m["avg_glances"]), avg_reward=float(m["avg_reward"]),
            per_object={name: dict(accuracy=float(a), glances=float(g)) for name, a, g in
                        zip(object_names, m["per_object_accuracy"], m["per_object_glances"])})
        if "accuracy_se" in m:
            out[mode].update(accuracy_se=float(m["accuracy_se"]), avg_glances_se=float(m["avg_glances_se"]))
            for name, e in zip(object_names, m["per_object_accuracy_se"]):
                out[mode]["per_object"][name]["accuracy_se"] = float(e)
    return out
