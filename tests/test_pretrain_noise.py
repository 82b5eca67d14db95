"""Pre-training observes as the env does when the env is noisy (the mesh sets' observation noise and
random cell shift: the authors shift every pre-training sequence too), and as plain table lookups
otherwise."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from hapticjax import env as env_lib
from hapticjax.config import Config, EnvConfig, PretrainConfig
from hapticjax.networks import init_params, model_for_table
from hapticjax.pretrain import make_pretrain, observe, observe_noisy, random_sequences, run_host_loop
from hapticjax.table import grid_index

NOISY = EnvConfig(random_shift=True, obs_noise_pos=0.002, obs_noise_rot=1.5)
GRID = 9


def small_objects_table():
    """3 objects, each felt only in the central 3 x 3 cells of a 9 x 9 grid (so it can shift by -3..3
    cells per axis), a distinct image and height each."""
    from hapticjax.table import GlanceTable  # noqa: PLC0415
    k = 3
    pressure = np.zeros((k, GRID, GRID, 16, 16), np.float32)
    pose = np.zeros((k, GRID, GRID, 7), np.float32)
    axis = np.linspace(-0.15, 0.15, GRID)
    pose[..., 0], pose[..., 1], pose[..., 2], pose[..., 3] = axis[None, :, None], axis[None, None, :], 0.01, 1.0
    for obj in range(k):
        pressure[obj, 3:6, 3:6, 2 * obj:2 * obj + 3, :] = 1.0
        pose[obj, 3:6, 3:6, 2] = 0.02 + 0.005 * obj
    return GlanceTable(pressure=jnp.asarray(pressure), pose=jnp.asarray(pose),
                       lo=jnp.array([-0.15, -0.15], jnp.float32), hi=jnp.array([0.15, 0.15], jnp.float32),
                       object_names=("a", "b", "c"), param_names=("x", "y"), features=())


def test_a_noisy_sequence_reads_its_shifted_cells_and_a_noisy_pose():
    fixture_table = small_objects_table()
    params = env_lib.make_params(NOISY)
    objects, positions = random_sequences(jax.random.PRNGKey(0), 3, 60, 4, 2)
    pressure, pose = observe_noisy(jax.random.PRNGKey(1), fixture_table, objects, positions, params)
    clean_p, clean_pose = observe(fixture_table, objects, positions)
    assert pressure.shape == clean_p.shape and pose.shape == clean_pose.shape
    # the shift a sequence got: the one its reset draws (the same key path as observe_noisy)
    keys = jax.random.split(jax.random.PRNGKey(1), objects.shape[0])
    shifts = np.stack([np.asarray(env_lib.reset(k, params, fixture_table, object_index=o)[1].shift)
                       for k, o in zip(keys, objects)])
    assert (shifts != 0).any(axis=1).mean() > 0.5          # most sequences are shifted ...
    assert len({tuple(s) for s in shifts}) > 5             # ... by different amounts
    index = np.asarray(jax.vmap(jax.vmap(lambda a: grid_index(fixture_table, a)))(positions))
    read = np.clip(index - shifts[:, None, :], 0, GRID - 1)
    want = np.asarray(fixture_table.pressure)[np.asarray(objects)[:, None], read[..., 0], read[..., 1]]
    np.testing.assert_array_equal(np.asarray(pressure), want)   # the pressure is never noisy
    # the observed position: the cell read's, moved by the cells shifted, plus ~2 mm of noise
    pitch = 0.3 / (GRID - 1)
    expect_xy = np.asarray(fixture_table.pose)[np.asarray(objects)[:, None], read[..., 0], read[..., 1], :2] \
        + (index - read) * pitch
    err = np.asarray(pose)[..., :2] - expect_xy
    assert 0.0015 < err.std() < 0.0025 and abs(err.mean()) < 0.0005
    # without noise the same call is the table lookup
    quiet = env_lib.make_params(EnvConfig())
    p0, q0 = observe_noisy(jax.random.PRNGKey(1), fixture_table, objects, positions, quiet)
    np.testing.assert_array_equal(np.asarray(p0), np.asarray(clean_p))
    np.testing.assert_array_equal(np.asarray(q0), np.asarray(clean_pose))


def test_noisy_pretraining_draws_fresh_noise_each_update_and_still_learns(fixture_table):
    pc = PretrainConfig(sequences_per_object=300, min_len=1, max_len=3, batch_size=96, lr=3e-3, epochs=2)
    quiet, noisy = Config(pretrain=pc), Config(pretrain=pc, env=NOISY)
    model = model_for_table(quiet.model, fixture_table)
    params = init_params(model, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    pq = make_pretrain(quiet, fixture_table, model, eval_per_length=60)
    pn = make_pretrain(noisy, fixture_table, model, eval_per_length=60)
    state_q, index = jax.jit(pq.prepare)(key, params, fixture_table)
    state_n, index_n = jax.jit(pn.prepare)(key, params, fixture_table)
    np.testing.assert_array_equal(np.asarray(index), np.asarray(index_n))   # the same sequences, same order
    # the same update on the same sequences, twice: the noisy one differs from the clean one and from
    # itself a step later (its key advances), the clean one repeats exactly
    idx = index[0, 0]
    step_q, step_n = jax.jit(pq.step), jax.jit(pn.step)
    (_, _, _, _, kq1), lq1 = step_q(state_q, idx, fixture_table)
    (_, _, _, _, kn1), ln1 = step_n(state_n, idx, fixture_table)
    _, ln2 = step_n((state_n[0], state_n[1], state_n[2], state_n[3], kn1), idx, fixture_table)
    _, lq2 = step_q((state_q[0], state_q[1], state_q[2], state_q[3], kq1), idx, fixture_table)
    assert float(lq1) == float(lq2)
    assert float(ln1) != float(lq1) and float(ln1) != float(ln2)
    # run.py's host loop: the scan's prepare, step and finish called one by one (test_pretrain checks
    # that they equal the scan on the clean env; the noise is inside the step, the same in both)
    _, m = run_host_loop(pn, key, params, fixture_table)
    acc = np.asarray(m["accuracy_per_length"])
    assert np.isfinite(float(m["loss"])) and acc[-1] > 0.2 and acc[-1] > acc[0]   # chance: 1/13


def test_a_clean_env_pretrains_exactly_as_plain_lookups(fixture_table):
    """The noise-free path is the table lookup: a config whose env is noisy only in a way that reads
    nothing differently (no shift, no noise, but a different b) pre-trains to the same parameters."""
    pc = PretrainConfig(sequences_per_object=40, max_len=2, batch_size=26, epochs=1)
    a = Config(pretrain=pc)
    b = dataclasses.replace(a, env=dataclasses.replace(a.env, b=0.5))
    model = model_for_table(a.model, fixture_table)
    params = init_params(model, jax.random.PRNGKey(0))
    pa, _ = jax.jit(make_pretrain(a, fixture_table, model, 10).pretrain)(jax.random.PRNGKey(3), params, fixture_table)
    pb, _ = jax.jit(make_pretrain(b, fixture_table, model, 10).pretrain)(jax.random.PRNGKey(3), params, fixture_table)
    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not a.env.noisy
