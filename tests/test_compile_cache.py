"""The persistent compilation cache: a second process running the same tiny training epoch loads its
programs from `<HAPTICJAX_CACHE>/xla` instead of compiling them (jax's cache-hit events), the CLI turns
it on, HAPTICJAX_NO_COMPILE_CACHE turns it off, and a directory already configured is kept."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TEST_XLA_FLAGS

ROOT = str(Path(__file__).parent.parent)

EPOCH = r"""
import json, os, sys, time
from pathlib import Path
import jax, jax.numpy as jnp
jax.config.update("jax_platforms", "cpu")
from hapticjax import compile_cache
events = {}
jax.monitoring.register_event_listener(lambda name, **kw: events.__setitem__(name, events.get(name, 0) + 1))
where = compile_cache.enable()
from hapticjax.config import Config, TrainConfig
from hapticjax.table import load_or_build_table
from hapticjax.train import TrainState, make_train
table = load_or_build_table("composite", 7, progress=False, directory=Path(os.environ["TABLE_CACHE"]))
cfg = Config(train=TrainConfig(epochs=1, episodes=25, batch_size=25))
tr = make_train(cfg, table)
t0 = time.perf_counter()
params, _ = jax.jit(tr.fresh_params_fn)(jax.random.PRNGKey(0), table)
loss = None
if not os.environ.get("INIT_ONLY"):     # the off switch needs no epoch: fresh parameters compile too
    state = TrainState(params=params, opt_state=jax.jit(tr.tx.init)(params))
    state, m = tr.epoch(state, jax.random.PRNGKey(1), jnp.float32(0.25))
    loss = float(m["loss"])
print("RESULT" + json.dumps(dict(dir=None if where is None else str(where), loss=loss,
                                 seconds=time.perf_counter() - t0,
                                 hits=events.get("/jax/compilation_cache/cache_hits", 0),
                                 misses=events.get("/jax/compilation_cache/cache_misses", 0))))
"""


@pytest.fixture(scope="module")
def table_cache(composite_g7):
    """The directory holding the grid-7 composite table (the hapticjax cache: conftest's composite_g7
    put it there)."""
    from hapticjax.table import cache_dir
    return cache_dir()


def clean_env() -> dict:
    """This environment without the test run's own compilation-cache settings (conftest), its XLA flags
    the tests' own (LLVM level 0: these processes compile in about half the time of XLA's default)."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR") and not k.startswith("JAX_PERSISTENT_CACHE_")}
    return dict(env, XLA_FLAGS=TEST_XLA_FLAGS)


def run_epoch(table_cache: Path, cache: Path, **env_extra) -> dict:
    """One fresh process: fresh parameters and one training epoch (one update of 25 episodes) on the
    grid-7 table, with HAPTICJAX_CACHE=cache; jax's compilation-cache events counted."""
    env = clean_env()
    env.update(HAPTICJAX_CACHE=str(cache), TABLE_CACHE=str(table_cache), PYTHONPATH=ROOT, **env_extra)
    p = subprocess.run([sys.executable, "-c", EPOCH], capture_output=True, text=True, env=env,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads([l for l in p.stdout.splitlines() if l.startswith("RESULT")][-1][len("RESULT"):])


def entries(directory: Path) -> set:
    return {p.name for p in directory.rglob("*") if p.is_file()} if directory.exists() else set()


@pytest.fixture(scope="module")
def first(table_cache, tmp_path_factory):
    """The first process on an empty HAPTICJAX_CACHE: it compiles and stores."""
    cache = tmp_path_factory.mktemp("first")
    return cache, run_epoch(table_cache, cache)


def test_second_process_hits_the_cache(table_cache, first):
    cache, first = first
    xla = cache / "xla"
    assert first["dir"] == str(xla)
    stored = entries(xla)
    assert first["hits"] == 0 and first["misses"] > 0 and len(stored) >= 2, (first, stored)
    second = run_epoch(table_cache, cache)
    assert second["hits"] >= 2, second                       # the parameters' init and the epoch at least
    assert second["misses"] < first["misses"], (first, second)
    assert second["loss"] == first["loss"]                   # the cached program computes the same


def test_off_switch(table_cache, tmp_path):
    out = run_epoch(table_cache, tmp_path, HAPTICJAX_NO_COMPILE_CACHE="1", INIT_ONLY="1")
    assert out["dir"] is None and out["hits"] == 0
    assert not (tmp_path / "xla").exists()


def test_keeps_a_configured_dir(table_cache, tmp_path):
    """JAX_COMPILATION_CACHE_DIR is kept: the entries go there, none to the hapticjax cache (fresh
    parameters suffice to compile; threshold 0 so that every program is stored)."""
    mine = tmp_path / "mine"
    out = run_epoch(table_cache, tmp_path / "hj", JAX_COMPILATION_CACHE_DIR=str(mine), INIT_ONLY="1",
                    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    assert out["dir"] == str(mine) and out["misses"] > 0
    assert entries(mine) and not (tmp_path / "hj" / "xla").exists()


def test_default_dir_follows_the_table_cache(monkeypatch, tmp_path):
    from hapticjax import compile_cache, table
    monkeypatch.setenv("HAPTICJAX_CACHE", str(tmp_path))
    assert compile_cache.default_dir() == table.cache_dir() / "xla"
    monkeypatch.delenv("HAPTICJAX_CACHE")
    assert compile_cache.default_dir() == table.cache_dir() / "xla"


def test_enable_keeps_the_sessions_dir():
    """In this process conftest configured a cache: enable() returns it and changes nothing."""
    import jax
    from hapticjax import compile_cache
    before = jax.config.jax_compilation_cache_dir
    assert before
    assert compile_cache.enable("/nonexistent/elsewhere") == Path(before)
    assert jax.config.jax_compilation_cache_dir == before


def test_cli_enables_it(tmp_path):
    env = clean_env()
    env.update(HAPTICJAX_CACHE=str(tmp_path), PYTHONPATH=ROOT)
    code = ("import sys, jax; from hapticjax import cli; rc = cli.main(['optimal', '--json']); "
            "print('DIR', jax.config.jax_compilation_cache_dir, rc)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert f"DIR {tmp_path / 'xla'} 0" in p.stdout
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env=dict(env, HAPTICJAX_NO_COMPILE_CACHE="1"))
    assert "DIR None 0" in p.stdout
