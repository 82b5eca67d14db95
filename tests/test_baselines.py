"""Baselines from the glance table (hapticjax/baselines.py): the Bayes-greedy oracle and random fixed-N
glances, checked where the answer is known (a set told apart by one cell, the composite set's analytic
optimum, identical objects) and through the CLI."""

import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import cli_in_process, feature_image, make_fixture_table

from hapticjax import baselines, optimal, shift_baselines
from hapticjax.table import GlanceTable
from hapticjax.world.objects import COMPOSITE_TABLE_I

ROOT = Path(__file__).resolve().parents[1]


def one_cell_table(k: int = 5, grid=(3, 3), cell=(2, 1)) -> GlanceTable:
    """k objects that look alike (blank image, same pose) everywhere but at one cell, where object i
    shows feature_image(i): one glance there tells them all apart, any other glance nothing."""
    pressure = np.zeros((k, *grid, 16, 16), np.float32)
    pose = np.zeros((k, *grid, 7), np.float32)
    pose[..., 2], pose[..., 3] = 0.03, 1.0
    for i in range(k):
        pressure[(i, *cell)] = feature_image(i)
    d = len(grid)
    return GlanceTable(pressure=jnp.asarray(pressure), pose=jnp.asarray(pose),
                       lo=-jnp.ones(d, jnp.float32), hi=jnp.ones(d, jnp.float32),
                       object_names=tuple(f"o{i}" for i in range(k)), param_names=("x", "y", "phi")[:d])


@pytest.mark.parametrize("grid, cell", [((3, 3), (2, 1)), ((3, 3, 4), (0, 2, 3))])
def test_oracle_takes_the_one_telling_glance(grid, cell):
    model = baselines.table_model(one_cell_table(grid=grid, cell=cell))
    assert model.num_cells == int(np.prod(grid))
    res = baselines.oracle(model, n_max=10, episodes=20, b=0.25)
    assert res["accuracy"] == 1.0
    assert res["glances"] == 1.0 and res["glance_histogram"] == {"1": 100}
    assert res["first_cell"] == int(np.ravel_multi_index(cell, grid))
    expected = {name: -1.0 + 2.0 * i / (g - 1) for name, i, g in zip(("x", "y", "phi"), cell, grid)}
    assert res["first_glance"] == pytest.approx(expected)
    assert res["reward"] == pytest.approx(1.0 - 2 * 0.25 / 10)
    # a random glance finds the telling cell with probability 1 / C, else guesses among k
    rnd = baselines.random_fixed_n(model, ns=(1,), episodes=400)["1"]
    c, k = model.num_cells, 5
    assert abs(rnd["accuracy"] - (1 / c + (1 - 1 / c) / k)) < 4 * rnd["se"]


def test_identical_objects_tie_fairly_and_the_oracle_stops():
    """Two objects with the same entry at every cell: the guess is a coin flip for each (argmax would
    always say object 0), and the oracle stops after its one forced glance instead of glancing to N_max."""
    table = one_cell_table(k=3)
    p = np.asarray(table.pressure).copy()
    p[1] = p[0]
    model = baselines.table_model(table.replace(pressure=jnp.asarray(p)))
    rnd = baselines.random_fixed_n(model, ns=(3,), episodes=600)["3"]
    for obj in (0, 1):
        assert 0.3 < rnd["per_object"][obj] < 0.7
    res = baselines.oracle(model, n_max=10, episodes=300)
    assert res["reached_n_max"] == 0.0 and res["per_object_glances"] == [1.0, 1.0, 1.0]
    assert res["per_object_accuracy"][2] == 1.0
    assert all(0.38 < res["per_object_accuracy"][i] < 0.62 for i in (0, 1))


@pytest.fixture(scope="module")
def composite_summary():
    return baselines.baselines_summary(make_fixture_table(), episodes=200, n_max=10, b=0.25, shift=False)


def test_oracle_on_the_composite_fixture_against_the_analytic_optimum(composite_summary):
    o, opt = composite_summary["oracle"], optimal.expected_glances(COMPOSITE_TABLE_I)
    assert o["accuracy"] == 1.0 and o["reached_n_max"] == 0.0
    # greedy entropy reduction cannot beat the DP; on Table I it reaches it: 2.538 = 33/13
    assert o["glances"] >= opt.expected_glances - 1e-6
    assert o["glances"] <= opt.expected_glances + 0.5
    assert o["glances"] == pytest.approx(33 / 13)
    assert o["reward"] == pytest.approx(optimal.reward_optimal(COMPOSITE_TABLE_I, optimal.penalty(0.25, 10), 10)
                                        .expected_reward, abs=1e-6)
    assert composite_summary["analytic_optimum"]["expected_glances"] == pytest.approx(33 / 13)


def test_random_fixed_n_rises_with_n_and_stays_below_the_best_fixed_n(composite_summary):
    rnd = composite_summary["random_fixed_n"]
    assert list(rnd) == ["1", "2", "3", "4", "5", "6"]
    acc = [rnd[n]["accuracy"] for n in rnd]
    se = [rnd[n]["se"] for n in rnd]
    for n in range(1, 6):
        assert acc[n] >= acc[n - 1] - 2 * max(se[n], se[n - 1])
    assert acc[-1] > acc[0] + 10 * se[0]
    for n, a, s in zip(rnd, acc, se):
        assert 0 < s < 0.05
        assert a <= optimal.fixed_n_accuracy(COMPOSITE_TABLE_I, int(n)) + 3 * s


def test_noise_model_and_arguments_are_checked():
    model = baselines.table_model(one_cell_table())
    with pytest.raises(ValueError, match="pressure"):
        baselines.NoiseModel(pressure=0.0)
    with pytest.raises(ValueError, match="n_max"):
        baselines.oracle(model, n_max=0)
    with pytest.raises(ValueError, match="threshold"):
        baselines.oracle(model, threshold=1.5)
    with pytest.raises(ValueError, match="N must"):
        baselines.random_fixed_n(model, ns=(0,))


# ------------------------------------------------------------------------- the env's random cell shift

def hidden_dot_table(grid=(5, 3), at=(2, 1)) -> GlanceTable:
    """Two objects that press the pad at one cell only (distinct images there), blank elsewhere: under
    the env's random shift the dot lies at any of the 15 cells with equal chance (its footprint is one
    cell, so every shift in -2..2 x -1..1 keeps it on the grid)."""
    pressure = np.zeros((2, *grid, 16, 16), np.float32)
    pressure[(0, *at)] = feature_image(0)
    pressure[(1, *at)] = feature_image(1)
    pose = np.zeros((2, *grid, 7), np.float32)
    pose[..., 0] = np.linspace(-0.15, 0.15, grid[0])[None, :, None]
    pose[..., 1] = np.linspace(-0.15, 0.15, grid[1])[None, None, :]
    pose[..., 2], pose[..., 3] = 0.01, 1.0
    pose[(slice(None), *at, 2)] = 0.03
    return GlanceTable(pressure=jnp.asarray(pressure), pose=jnp.asarray(pose),
                       lo=jnp.array([-0.15, -0.15], jnp.float32), hi=jnp.array([0.15, 0.15], jnp.float32),
                       object_names=("a", "b"), param_names=("x", "y"))


@pytest.fixture(scope="module")
def dot():
    table = hidden_dot_table()
    model = baselines.table_model(table)
    return table, model, shift_baselines.shift_model(model, table)


def test_the_hypotheses_are_the_shifts_the_env_draws(dot):
    _, _, sm = dot
    assert sm.num_hypotheses == 30 and list(sm.log_prior) == pytest.approx([-np.log(2 * 15)] * 30)
    got = {(int(o), tuple(int(v) for v in s)) for o, s in zip(sm.objects, sm.shifts)}
    assert got == {(o, (sx, sy)) for o in (0, 1) for sx in range(-2, 3) for sy in range(-1, 2)}
    # a glance at the cell the shift moved the dot to reads the dot
    h = int(np.flatnonzero((sm.objects == 1) & (sm.shifts[:, 0] == 2) & (sm.shifts[:, 1] == -1))[0])
    assert sm.read[np.ravel_multi_index((4, 0), (5, 3)), h] == np.ravel_multi_index((2, 1), (5, 3))


def test_the_hypotheses_and_their_observations_are_the_envs():
    """Checked against env.py itself: the shifts env.random_shift draws (many keys) are the model's, and
    the env's noise-free observation of a shifted object, pad x, y taken relative to the glanced cell's
    centre and whitened, is the model's prediction, for every (hypothesis, cell). The second object's
    footprint touches the x = 0 edge, so shifted glances near that edge read the clamped edge cell: the
    env shows that column twice, and the model must too."""
    import dataclasses

    import jax

    from hapticjax import env as env_lib
    from hapticjax.config import EnvConfig
    from hapticjax.table import action_of_index

    table = hidden_dot_table()
    p = np.asarray(table.pressure).copy()
    p[1] = 0.0
    p[1, 0:2, 1] = feature_image(3)
    table = table.replace(pressure=jnp.asarray(p))
    noise = baselines.NoiseModel()
    sm = shift_baselines.shift_model(baselines.table_model(table, noise), table)
    params = env_lib.make_params(dataclasses.replace(EnvConfig(), random_shift=True))
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    for obj in (0, 1):
        drawn = jax.vmap(lambda k: env_lib.random_shift(k, params, table, obj))(keys)
        assert {tuple(map(int, d)) for d in np.asarray(drawn)} == {
            tuple(map(int, s)) for s in sm.shifts[sm.objects == obj]}
    assert sm.num_hypotheses == 15 + 4 * 3       # object 1: x shifts 0..3 (footprint 0..1), y -1..1
    grid = table.cells
    centre = baselines.cell_positions(grid, np.asarray(table.lo), np.asarray(table.hi), table.param_names)

    def env_obs(h, c):
        idx = jnp.asarray(np.unravel_index(c, grid), jnp.int32)
        state = env_lib.EnvState(object_index=jnp.int32(sm.objects[h]), glances=jnp.int32(0),
                                 done=jnp.bool_(False), correct=jnp.bool_(False), offset=jnp.zeros(2),
                                 shift=jnp.asarray(sm.shifts[h], jnp.int32))
        obs = env_lib.glance_observation(jax.random.PRNGKey(1), state, action_of_index(table, idx),
                                         params.replace(obs_pos_noise=0.0, obs_rot_noise=0.0), table)
        pose = np.asarray(obs.pose, np.float64)
        pose[:3] -= centre[np.unravel_index(c, grid)]
        return np.concatenate([np.asarray(obs.pressure).ravel() / noise.pressure, pose[:3] / noise.position,
                               pose[3:] / noise.rotation])

    twice = 0
    for h in range(sm.num_hypotheses):
        for c in range(sm.table.num_cells):
            np.testing.assert_allclose(sm.predicted(np.asarray(c), np.asarray(h)), env_obs(h, c), atol=1e-3)
            twice += int(sm.read[c, h] != c - sm.shifts[h, 0] * grid[1] - sm.shifts[h, 1]
                         and np.asarray(table.pressure)[sm.objects[h]].reshape(-1, 256)[sm.read[c, h]].any())
    assert twice > 0                             # the clamped edge column was read


def test_random_glances_under_the_shift_find_the_dot_as_often_as_chance_says(dot):
    """A random cell hits the dot with probability 1/15 and then tells the object; a miss leaves a coin
    flip: accuracy(N) = 1 - (14/15)^N / 2. Without the shift modelled, random glances see the dot
    where the table holds it."""
    _, model, sm = dot
    got = shift_baselines.random_fixed_n_shifted(sm, ns=(1, 3, 6), episodes=3000, seed=5)
    for n, r in got.items():
        assert abs(r["accuracy"] - (1 - 0.5 * (14 / 15) ** int(n))) < 4 * r["se"], (n, r)


@pytest.mark.parametrize("n_max", [10, 20])
def test_the_shift_oracle_searches_cell_by_cell_and_stops_at_the_dot(dot, n_max):
    """The dot is equally likely at each of the 15 cells and a miss tells only where it is not, so the
    greedy oracle glances at new cells until it hits: with N_max >= 15 always right after (1 + ... + 15)
    / 15 = 8 glances; with N_max = 10 it finds the dot with probability 10/15 (accuracy 5/6) after
    (1 + ... + 10) / 15 + 10 * 5/15 = 7 glances. The oracle that ignores the shift reads the table's
    dot cell and is right after one glance: a reference no policy facing the shift can reach."""
    _, model, sm = dot
    o = shift_baselines.oracle_shifted(sm, n_max=n_max, episodes=600, b=0.25, seed=7)
    acc, glances = (1.0, 8.0) if n_max == 20 else (5 / 6, 7.0)
    assert abs(o["accuracy"] - acc) <= max(4 * o["accuracy_se"], 1e-12), o["accuracy"]
    assert abs(o["glances"] - glances) < 4 * o["glances_se"], o["glances"]
    assert o["hypotheses"] == 30 and o["look_aheads"] <= 2 ** 15
    plain = baselines.oracle(model, n_max=n_max, episodes=20)
    assert plain["accuracy"] == 1.0 and plain["glances"] == 1.0


def test_without_room_to_shift_the_shift_baselines_are_the_plain_ones():
    """The composite fixture's objects cover the grid's edges (one shift each, 0): the shift oracle is
    exact at the analytic optimum E[N_opt] = 33/13, as the plain one, and the random baseline agrees."""
    table = make_fixture_table()
    model = baselines.table_model(table)
    sm = shift_baselines.shift_model(model, table)
    assert sm.num_hypotheses == 13 and not sm.shifts.any()
    o = shift_baselines.oracle_shifted(sm, n_max=10, episodes=40)
    assert o["accuracy"] == 1.0 and o["glances"] == pytest.approx(33 / 13)
    a = baselines.random_fixed_n(model, ns=(2, 4), episodes=600, seed=1)
    b = shift_baselines.random_fixed_n_shifted(sm, ns=(2, 4), episodes=600, seed=2)
    for n in ("2", "4"):
        assert abs(a[n]["accuracy"] - b[n]["accuracy"]) < 4 * np.hypot(a[n]["se"], b[n]["se"])


def test_a_periodic_axis_reports_its_cells_own_angle():
    """phi over [-45, 45) degrees in 2 cells is periodic (hi = lo + period): cell 1 is 0 degrees, not the
    +45 degrees (the same angle as cell 0) that the non-periodic formula gives."""
    table = one_cell_table(k=2, grid=(3, 3, 2), cell=(1, 1, 1)).replace(
        lo=jnp.array([-1.0, -1.0, -np.pi / 4]), hi=jnp.array([1.0, 1.0, np.pi / 4]), periodic=(False, False, True))
    model = baselines.table_model(table)
    assert model.cell_params(int(np.ravel_multi_index((1, 1, 1), (3, 3, 2))))["phi"] == pytest.approx(0.0)
    assert model.cell_params(0)["phi"] == pytest.approx(-np.pi / 4)


# ------------------------------------------------------------------------------------------ the CLI

def _cli(*args, timeout=240):
    """`hapticjax baselines ARGS` in this process (conftest.cli_in_process)."""
    return cli_in_process("baselines", *args, cwd=ROOT, timeout=timeout)


def test_cli_prints_and_writes_the_json(tmp_path):
    out = tmp_path / "b.json"
    r = _cli("--objects", "composite", "--grid", "7", "--episodes", "20", "--n-max", "6", "--quiet",
             "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "random glances, fixed N" in r.stdout and "Bayes-greedy oracle" in r.stdout
    s = json.loads(out.read_text())
    assert {"num_objects", "object_names", "grid", "num_cells", "noise", "random_fixed_n", "oracle",
            "analytic_optimum", "objects", "command"} <= set(s)
    assert s["num_objects"] == 13 and s["grid"] == [7, 7] and list(s["random_fixed_n"]) == [str(n) for n in range(1, 7)]
    assert {"accuracy", "accuracy_se", "glances", "glances_se", "reward", "per_object_accuracy",
            "per_object_glances", "first_glance"} <= set(s["oracle"])
    assert s["oracle"]["n_max"] == 6 and s["oracle"]["accuracy"] == 1.0
    assert s["oracle"]["glances"] >= 33 / 13 - 1e-6
    assert s["random_shift"] is False   # the composite set's env has no shift


def test_cli_models_the_shift_when_asked(tmp_path):
    out = tmp_path / "b.json"
    r = _cli("--objects", "composite", "--grid", "7", "--episodes", "10", "--fixed-n", "1,2", "--random-shift",
             "--quiet", "--json", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(out.read_text())
    assert s["random_shift"] is True and s["oracle"]["hypotheses"] >= s["num_objects"]
    assert "hypotheses, the env's prior" in r.stdout and s["analytic_optimum"] is None


@pytest.mark.parametrize("args, needle", [
    (("--n-max", "0"), "--n-max"),
    (("--objects", "no_such_set"), "no_such_set"),
    (("--episodes", "0"), "--episodes"),
    (("--b", "1.5"), "--b"),
    (("--sigma-pressure", "-1"), "pressure"),
    (("--fixed-n", "0,2"), "--fixed-n"),
])
def test_cli_bad_input_exits_2_with_one_line(tmp_path, args, needle):
    out = tmp_path / "b.json"
    r = _cli("--grid", "7", *args, "--json", str(out))
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert r.stdout == "" and not out.exists()


def test_cli_unwritable_json_exits_2_before_any_work(tmp_path):
    r = _cli("--grid", "7", "--json", str(tmp_path / "missing" / "b.json"))
    assert r.returncode == 2 and "does not exist" in r.stderr and r.stdout == ""
