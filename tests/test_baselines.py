"""Baselines from the glance table (hapticjax/baselines.py): the Bayes-greedy oracle and random fixed-N
glances, checked where the answer is known (a set told apart by one cell, the composite set's analytic
optimum, identical objects) and through the CLI."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import feature_image, make_fixture_table

from hapticjax import baselines, optimal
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
    return baselines.baselines_summary(make_fixture_table(), episodes=200, n_max=10, b=0.25)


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


# ------------------------------------------------------------------------------------------ the CLI

def _cli(*args, timeout=240):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-m", "hapticjax.cli", "baselines", *args], capture_output=True,
                          text=True, env=env, timeout=timeout, cwd=ROOT)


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
