"""The env as a library: hapticjax.make (jit, vmap, spaces), AutoReset, the Gymnasium adapter, and the
docs/api.md example run as written (on the grid-7 table)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hapticjax
from hapticjax import api
from hapticjax.config import ConfigError, EnvConfig
from hapticjax.table import lookup
from hapticjax.world.objects import COMPOSITE_TABLE_I, SOCKETS

ROOT = Path(__file__).resolve().parents[1]
GRID = 7


def _python(code: str, timeout: int = 120, **env) -> subprocess.CompletedProcess:
    """Run `code` in a fresh interpreter on this checkout (CPU, the same table cache)."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": path, "JAX_PLATFORMS": "cpu", **env})


@pytest.fixture(scope="module")
def env():
    return hapticjax.make("composite", grid=GRID, progress=False)


def socket(env, s):
    return env.glance_action(jnp.asarray(SOCKETS[s]))


def test_import_is_light_and_make_is_lazy():
    r = _python("import sys, hapticjax; assert 'jax' not in sys.modules, 'import hapticjax imported jax'; print('ok')")
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
    assert hapticjax.make is api.make and "make" in dir(hapticjax)
    with pytest.raises(AttributeError):
        hapticjax.no_such_name  # noqa: B018


def test_make_describes_the_task(env):
    assert env.num_objects == 13 and env.glance_dim == 2 and env.num_decisions == 2
    assert env.param_names == ("x", "y") and env.table.grid == GRID
    p = env.default_params
    assert float(p.b) == 0.25 and int(p.n_max) == 10 and env.max_decisions(p) == 11
    act, obs = env.action_space(p), env.observation_space(p)
    assert act.spaces["decision"].n == 2 and act.spaces["label"].n == 13
    assert act.spaces["glance"].shape == (2,) and np.all(act.spaces["glance"].low == -1)
    assert obs.spaces["pressure"].shape == (16, 16) and obs.spaces["pose"].shape == (7,)
    assert np.all(obs.spaces["pressure"].low == 0) and np.all(obs.spaces["pressure"].high == 1)
    # without params the spaces and sizes come from the config: usable inside jit too
    in_jit = jax.jit(lambda: (jnp.float32(env.observation_space().spaces["pose"].high[0]), env.max_decisions()))()
    assert float(in_jit[0]) == pytest.approx(obs.spaces["pose"].high[0]) and int(in_jit[1]) == 11
    fixed = hapticjax.make("composite", grid=GRID, progress=False, fixed_n=3, b=0.5)
    assert fixed.max_decisions() == 4 and float(fixed.default_params.b) == 0.5


@pytest.mark.parametrize("options, match", [
    ({"bogus": 1}, "unknown env option 'bogus'"), ({"b": 1.5}, "b: must lie"), ({"fixed_n": 11}, "fixed_n"),
])
def test_make_bad_options_raise_one_line(options, match):
    with pytest.raises(ConfigError, match=match) as e:
        hapticjax.make("composite", grid=GRID, progress=False, **options)
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="unknown object set"):
        hapticjax.make("no_such_set", grid=GRID, progress=False)


def test_reset_step_jit_and_vmap(env):
    """A scripted episode (glance at every socket, then STOP) through jit(vmap(step)) for every object
    equals the table and Eq. 2's rewards; unbatched calls give the same."""
    p, k = env.default_params, env.num_objects
    keys = jax.random.split(jax.random.PRNGKey(0), k)
    reset = jax.jit(jax.vmap(env.reset, (0, None, 0)))
    step = jax.jit(jax.vmap(env.step, (0, 0, 0, None)))
    table_at = jax.jit(jax.vmap(lambda o, g: lookup(env.table, o, g), (0, None)))
    inside = jax.jit(lambda o: jax.vmap(env.observation_space(p).contains)(o).all())
    obs, state = reset(keys, p, jnp.arange(k))
    assert np.all(np.asarray(obs.pressure) == 0) and np.all(np.asarray(obs.pose) == 0)
    assert np.array_equal(state.object_index, np.arange(k))
    for s in range(4):
        a = {"decision": jnp.zeros(k, jnp.int32), "glance": jnp.tile(socket(env, s), (k, 1)),
             "label": jnp.zeros(k, jnp.int32)}
        obs, state, reward, done, info = step(keys, state, a, p)
        want = table_at(jnp.arange(k), socket(env, s))
        np.testing.assert_array_equal(obs.pressure, want[0])
        np.testing.assert_array_equal(obs.pose, want[1])
        np.testing.assert_allclose(reward, -0.05, rtol=1e-6)
        assert not np.any(done) and np.all(info["glanced"]) and np.all(info["glances"] == s + 1)
        assert bool(inside(obs))
    labels = (jnp.arange(k) + jnp.arange(k) % 2) % k          # every other object labelled wrong
    stop = api.Action(jnp.ones(k, jnp.int32), jnp.tile(socket(env, 0), (k, 1)), labels)   # STOP ignores the glance
    obs, state, reward, done, info = step(keys, state, stop, p)
    right = np.arange(k) % 2 == 0
    np.testing.assert_array_equal(reward, np.where(right, 1.0, -1.0))
    assert np.all(done) and np.array_equal(info["correct"], right) and np.array_equal(state.correct, right)
    assert np.all(np.asarray(obs.pressure) == 0), "a STOP glances at nothing: the empty observation"
    # a finished episode ignores further steps
    _, _, reward2, done2, info2 = step(keys, state, stop, p)
    assert np.all(reward2 == 0) and np.all(done2) and not np.any(info2["stopped"])
    # unbatched, unjitted: the same as element 4 of the batch
    o1, s1 = env.reset(keys[4], p, 4)
    o1, s1, r1, _, _ = env.step(keys[4], s1, {"decision": 0, "glance": socket(env, 2), "label": 0}, p)
    np.testing.assert_array_equal(o1.pressure, lookup(env.table, 4, socket(env, 2))[0])
    assert float(r1) == pytest.approx(-0.05)


def test_params_are_traced_and_spaces_sample(env):
    """vmap over b: the glance penalty is Eq. 2 for each; the action space samples valid actions."""
    p = env.default_params
    bs = jnp.array([0.1, 0.5, 0.9])
    key = jax.random.PRNGKey(1)
    _, state = env.reset(key, p)

    def penalty(b):
        a = env.action_space(p).sample(key)
        a["decision"] = jnp.int32(api.GLANCE)
        return env.step(key, state, a, p.replace(b=b))[2]
    np.testing.assert_allclose(jax.jit(jax.vmap(penalty))(bs), -0.2 * np.asarray(bs), rtol=1e-6)
    space = env.action_space(p)
    a = jax.jit(jax.vmap(space.sample))(jax.random.split(key, 64))
    assert bool(jax.jit(lambda a: jax.vmap(space.contains)(a).all())(a))
    assert set(np.unique(a["decision"])) == {0, 1} and a["label"].max() < 13 and np.abs(a["glance"]).max() <= 1


def test_observation_space_holds_offset_observations(env):
    """With an object offset the observed pose leaves the table's range; the space widens with it."""
    cfg = EnvConfig(grid=GRID, object_offset=0.02)
    shifted = api.HapticEnv(env.table, cfg)
    p = shifted.default_params
    keys = jax.random.split(jax.random.PRNGKey(2), 256)
    edge = jnp.array([1.0, -1.0])       # a corner cell: the pose at the table's x edge
    wide_space, table_space = shifted.observation_space(p), env.observation_space()   # outside jit

    @jax.jit
    def observe(keys):
        _, state = jax.vmap(shifted.reset, (0, None))(keys, p)
        a = api.Action(jnp.zeros(256, jnp.int32), jnp.tile(edge, (256, 1)), jnp.zeros(256, jnp.int32))
        obs = jax.vmap(shifted.step, (0, 0, 0, None))(keys, state, a, p)[0]
        inside = lambda space: jax.vmap(space.contains)(obs).all()
        return inside(wide_space), inside(table_space)
    wide, narrow = observe(keys)
    assert bool(wide) and not bool(narrow), "offsets leave the table's range; the widened space holds them"


def test_auto_reset_returns_new_episode_and_final_obs(env):
    p = env.default_params
    auto = api.AutoReset(env)
    assert auto.num_objects == env.num_objects and auto.default_params.b == p.b
    key = jax.random.PRNGKey(3)
    step, astep = jax.jit(env.step), jax.jit(auto.step)
    _, state = env.reset(key, p, 5)
    glance = {"decision": 0, "glance": socket(env, 1), "label": 0}
    stop = {"decision": 1, "glance": socket(env, 1), "label": 5}
    k1, k2, k3 = jax.random.split(key, 3)
    # not done: identical to the plain env (its step key is split off), final_obs = obs
    o_a, s_a, r_a, d_a, info = astep(k1, state, glance, p)
    o_p, s_p, *_ = step(jax.random.split(k1)[0], state, glance, p)
    assert not bool(d_a) and int(s_a.glances) == 1 and float(r_a) == pytest.approx(-0.05)
    np.testing.assert_array_equal(o_a.pressure, o_p.pressure)
    np.testing.assert_array_equal(info["final_obs"].pressure, o_a.pressure)
    assert np.asarray(o_a.pressure).any(), "socket 1 of object 5 is felt"
    # done: the finished episode's last obs and state go to info, a fresh episode comes back
    o_d, s_d, r_d, d_d, info = astep(k2, s_a, stop, p)
    k_step, k_reset = jax.random.split(k2)
    o_final, s_final, *_ = step(k_step, s_a, stop, p)
    o_new, s_new = env.reset(k_reset, p)
    assert bool(d_d) and float(r_d) == 1.0 and bool(info["correct"]) and int(info["glances"]) == 1
    fs = info["final_state"]
    assert bool(fs.done) and bool(fs.correct) and int(fs.glances) == 1 and int(fs.object_index) == 5
    for a, b in zip(jax.tree.leaves(info["final_obs"]), jax.tree.leaves(o_final)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves((o_d, s_d)), jax.tree.leaves((o_new, s_new))):
        np.testing.assert_array_equal(a, b)
    assert not bool(s_d.done) and int(s_d.glances) == 0
    # the new episode runs: its (forced) first glance pays the penalty, where the plain env would pay 0
    _, s_next, r_next, _, _ = astep(k3, s_d, stop, p)
    assert float(r_next) == pytest.approx(-0.05) and int(s_next.glances) == 1
    assert float(step(k3, s_final, stop, p)[2]) == 0.0


# ------------------------------------------------------------------------------------------ gymnasium


def test_gym_adapter_passes_check_env():
    gymnasium = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    import hapticjax.gym as hgym
    env = gymnasium.make(hgym.ENV_ID, grid=GRID, progress=False, render_mode="rgb_array")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert not [str(w.message) for w in caught]
    # a scripted episode in numpy: object 7 = features (2, 3, 4, 4); glance at each socket, then STOP
    e = env.unwrapped
    obs, _ = e.reset(seed=0, options={"object_index": 7})
    assert e.observation_space.contains(obs) and not obs["pressure"].any()
    total = 0.0
    for s in range(4):
        obs, r, term, trunc, info = e.step({"decision": 0, "glance": np.asarray(socket(e.env, s)), "label": 0})
        total += r
        assert e.observation_space.contains(obs) and not term and not trunc and info["glances"] == s + 1
    assert obs["pressure"].any() and COMPOSITE_TABLE_I[7] == (2, 3, 4, 4)
    obs, r, term, trunc, info = e.step({"decision": 1, "glance": np.zeros(2, np.float32), "label": 7})
    assert term and not trunc and r == 1.0 and info["correct"] and total == pytest.approx(-0.2)
    assert e.render().shape == (16 * hgym.RENDER_SCALE, 16 * hgym.RENDER_SCALE, 3)
    # seeding: the same seed, the same object; bad input is refused
    def object_of(seed):
        e.reset(seed=seed)
        return int(e._state.object_index)
    assert object_of(4) == object_of(4) and len({object_of(s) for s in range(12)}) > 3
    with pytest.raises(ValueError, match="object_index"):
        e.reset(options={"object_index": 13})
    with pytest.raises(ValueError, match="not in the action space"):
        e.step({"decision": 2, "glance": np.zeros(2, np.float32), "label": 0})


def test_gym_without_gymnasium_says_how_to_install():
    r = _python("import sys; sys.modules['gymnasium'] = None\nimport hapticjax.gym")
    assert r.returncode == 1
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("ImportError: hapticjax.gym needs gymnasium: pip install 'hapticjax[gym]'"), r.stderr


# ------------------------------------------------------------------------------------------ docs


def docs_example() -> str:
    text = (ROOT / "docs" / "api.md").read_text()
    m = re.search(r"<!-- example:[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert m, "docs/api.md: the marked example block is missing"
    return m.group(1)


def test_docs_example_runs_and_reaches_the_optimum(env, monkeypatch, capsys):
    """The docs/api.md example as written (executed here, as a script), on the grid-7 table: the scripted
    policy classifies every object and takes the analytic optimum's 33/13 glances; random actions are
    near chance."""
    code = docs_example()
    assert len(code.splitlines()) <= 60
    monkeypatch.setenv("HAPTICJAX_EXAMPLE_GRID", str(GRID))
    exec(compile(code, "docs/api.md:example", "exec"), {"__name__": "__main__"})  # noqa: S102
    out = capsys.readouterr().out
    scripted = re.search(r"scripted: accuracy ([\d.]+)%, ([\d.]+) glances, reward ([-\d.]+)", out)
    rand = re.search(r"random: +accuracy ([\d.]+)%, ([\d.]+) glances \((\d+) episodes", out)
    assert scripted and rand, out
    assert float(scripted[1]) == 100.0 and float(scripted[2]) == pytest.approx(33 / 13, abs=1e-3)
    assert float(scripted[3]) == pytest.approx(1 - 0.05 * 33 / 13, abs=1e-3)
    assert 0.0 < float(rand[1]) < 20.0 and 1.0 <= float(rand[2]) < 4.0 and int(rand[3]) > 1000
