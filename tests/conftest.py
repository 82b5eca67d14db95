"""Shared fixtures.

`fixture_table` is a hand-made GlanceTable for UNIT TESTS ONLY (reward arithmetic, masking, log-probs,
shapes): a 7x7 grid where the 3x3 cells around each socket centre show a distinct image per feature and
a z-height per feature, and the centre row/column between sockets shows nothing, so results are known
in closed form. `real_table` is the MJX-built composite table at grid 7
(sockets at grid indices 1 and 5), used by the training and end-to-end tests.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hapticjax.world.objects import COMPOSITE_TABLE_I, NUM_FEATURES, SOCKETS

jax.config.update("jax_platforms", "cpu")
# Most of the suite's time is XLA:CPU compiling (LLVM code generation for each fused kernel: a tiny
# training epoch is ~340 kernels), not running. Two XLA flags for the test run (2-core CPU, jax 0.10.2,
# 2026-12-18, cold compilation cache): LLVM at optimisation level 1 instead of XLA's default 3 compiles
# the tiny config's epoch in 8.5 s instead of 12.9 s and runs it as fast (0.14-0.15 s; level 0: 6.1 s,
# but it runs 10x slower); XLA:CPU's older loop emitters instead of its MLIR fusion emitters compile it
# in 7.3 s. test_train.py alone: 217 s -> 183 s -> 161 s (user CPU 309 -> 243 -> 209 s); the MJX
# composite grid-7 reference-table test: 52 s -> 54 s -> 42 s. Every test passes under them. LLVM level
# 0 since 2026-12-18 evening: it compiles in about half the time again (the tiny config's programs 8.6 s
# of backend compile against 16.4 s at level 1) and the whole cold suite is faster although programs
# run slower (`.ci/run` in fresh clones of the same commit: 23 min 18 s / 2,655 s user against 28 min
# 29 s / 3,275 s; the MJX-bound HAM grid-4 reference check is the loser, 107 -> 257 s). Set
# before jax starts its backend, they reach the xdist workers and every subprocess a test starts with
# this environment; tests that set XLA_FLAGS for a subprocess of their own put TEST_XLA_FLAGS in front
# (test_parallel, test_multihost). A flag the caller's XLA_FLAGS already sets is left as it is.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false"
# The tests name the table engine where it matters (hapticjax.table.table_backend); a caller's
# preference in $HAPTICJAX_TABLE_BACKEND would change which table the others load.
os.environ.pop("HAPTICJAX_TABLE_BACKEND", None)
_flags = os.environ.get("XLA_FLAGS", "")
os.environ["XLA_FLAGS"] = " ".join([_flags] + [f for f in TEST_XLA_FLAGS.split() if f.split("=")[0] not in _flags]).strip()
# Except the MJX rollouts (table builds) of the test processes: they run far longer than they compile,
# so they are compiled at LLVM level 1 (the HAM grid-4 build and its reference rollout, 2-core CPU,
# 2026-12-20: 195 s at level 0, 141 s at level 1, 142 s at level 2; XLA's default is 3); a few-glance
# build or test that compiles longer than it runs goes back to level 0 (fresh_build's llvm_level_0,
# the mjx_llvm_level_0 fixture). CLI subprocesses build their (cached) tables under TEST_XLA_FLAGS
# alone; a CLI run in the test process (cli_in_process) builds at level 1.
from hapticjax.world import glance as _glance  # noqa: E402

_glance.COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}

@pytest.fixture
def mjx_llvm_level_0(monkeypatch):
    """The MJX rollouts this test makes compile under TEST_XLA_FLAGS alone (LLVM level 0): for a test of
    a few glances, whose programs compile far longer than they run (2-core CPU, cold cache: the compact
    rollout's ray-casting test 51.3 -> 30.7 s, the HAM primitives' C MuJoCo check 46.6 -> 34.5 s)."""
    monkeypatch.setattr(_glance, "COMPILER_OPTIONS", None)


# Many tests compile the same programs (a run and its resume, seeds vmapped and one by one, a CLI
# subprocess evaluating what the test process evaluated): one persistent compilation cache for the
# whole test run turns the repeats into cache hits. It is `<hapticjax cache>/xla`, the CLI's own, so a
# second `make test` loads what the first compiled. Set in the environment, it reaches the xdist
# workers and every subprocess a test starts (jax reads these variables at startup; the CLI keeps a
# configured directory); tests of the cache itself and of multi-process runs strip them.
_ROOT = Path(os.environ.get("HAPTICJAX_CACHE", Path.home() / ".cache" / "hapticjax"))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_ROOT / "xla"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.1")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
jax.config.update("jax_persistent_cache_min_entry_size_bytes",
                  int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))


def memory_maps() -> int:
    """How many memory maps this process has (Linux; 0 elsewhere)."""
    try:
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def release_compiled_programs() -> None:
    """Drop this process's compiled XLA programs (hapticjax's own per-process program caches and jax's).
    Each loaded XLA:CPU executable keeps its machine code in memory maps of its own (~11 for a small
    program); a worker that kept every program of the suite alive reached the kernel's limit
    (vm.max_map_count, 65,530 by default) after ~40 minutes and LLVM aborted the process ("Unable to
    allocate section memory", seen in fresh-clone runs and CI at 8e8730e). Later tests that need a
    dropped program load it from the persistent compilation cache."""
    import gc

    from hapticjax import pretrain, run
    from hapticjax.world import glance

    run._PROGRAMS.clear()
    pretrain._jitted_pieces.cache_clear()
    glance.batched_rollout.cache_clear()
    jax.clear_caches()
    gc.collect()


@pytest.fixture(autouse=True, scope="module")
def _release_programs_after_each_module(request):
    """After each test module: release_compiled_programs(). HAPTICJAX_TEST_MAPS=FILE appends the
    module's name and the process's memory maps before and after to FILE (to see what a module holds)."""
    yield
    before = memory_maps()
    release_compiled_programs()
    log = os.environ.get("HAPTICJAX_TEST_MAPS")
    if log:
        with open(log, "a") as f:
            f.write(f"{os.environ.get('PYTEST_XDIST_WORKER', 'main')} {request.module.__name__} {before} "
                    f"{memory_maps()}\n")


FIXTURE_GRID = 7
SOCKET_INDEX = {-0.1: 1, 0.1: 5}   # grid index of a socket coordinate on the 7-grid over [-0.15, 0.15]


def feature_image(f: int) -> np.ndarray:
    """A distinct 16x16 image per feature: a filled band whose rows encode the feature index."""
    img = np.zeros((16, 16), np.float32)
    img[2 * f: 2 * f + 3, :] = 1.0
    img[:, 15 - f] = 0.5
    return img


def make_fixture_table(features=COMPOSITE_TABLE_I, grid: int = FIXTURE_GRID):
    from hapticjax.table import GlanceTable
    k = len(features)
    pressure = np.zeros((k, grid, grid, 16, 16), np.float32)
    pose = np.zeros((k, grid, grid, 7), np.float32)
    axis = np.linspace(-0.15, 0.15, grid)
    pose[..., 0] = axis[None, :, None]
    pose[..., 1] = axis[None, None, :]
    pose[..., 2] = 0.01
    pose[..., 3] = 1.0
    for obj, feats in enumerate(features):
        for s, (sx, sy) in enumerate(SOCKETS):
            i, j = SOCKET_INDEX[sx], SOCKET_INDEX[sy]
            pressure[obj, i - 1:i + 2, j - 1:j + 2] = feature_image(feats[s])
            pose[obj, i - 1:i + 2, j - 1:j + 2, 2] = 0.02 + 0.005 * feats[s]
    return GlanceTable(pressure=jnp.asarray(pressure), pose=jnp.asarray(pose),
                       lo=jnp.array([-0.15, -0.15], jnp.float32), hi=jnp.array([0.15, 0.15], jnp.float32),
                       object_names=tuple(f"object{k}" for k in range(k)), param_names=("x", "y"),
                       features=tuple(tuple(f) for f in features))


def socket_action(s: int) -> jnp.ndarray:
    """The glance action in [-1, 1]^2 at the centre of socket s."""
    return jnp.asarray(SOCKETS[s], jnp.float32) / 0.15


@pytest.fixture(scope="session")
def fixture_table():
    assert NUM_FEATURES == 6
    return make_fixture_table()


def fresh_build(tmp_path_factory, name: str, objects, grid, llvm_level_0: bool = False):
    """`objects` at `grid` built with MJX ONCE per test run into a table cache of its own, fresh for
    this run (the first worker to ask builds it under a file lock; the others wait and load it), and
    copied into the hapticjax cache, where the CLI, the subprocesses and the other tests load it:
    (arrays, cache file, built in this run?, that fresh cache directory). Fresh: a table left in a
    user's cache by other code is never what a test of the build checks. `llvm_level_0`: the rollout
    compiles under TEST_XLA_FLAGS alone (LLVM level 0; else as the test process does, level 1), for a build that compiles far longer
    than it runs (the option is read when the rollout program is made: glance.batched_rollout keeps
    it for this module's later rollouts of the same shape)."""
    import filecmp
    import shutil

    from hapticjax import table
    from hapticjax.world import glance

    root = shared_dir(tmp_path_factory, name)
    cache = root / "tables"
    cache.mkdir(parents=True, exist_ok=True)
    with open(root / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        with pytest.MonkeyPatch.context() as m:
            if llvm_level_0:
                m.setattr(glance, "COMPILER_OPTIONS", None)
            arrays, path, built = table.load_or_build_arrays(objects, grid, progress=False, directory=cache,
                                                             backend="mjx")
        if built:
            (root / "BUILT").write_text("")
        # the run's build replaces a file of the same key left there before (an older build, other
        # flags): the tests in this process and the commands they start then read one table
        shared = table.cache_dir() / path.name
        if not (shared.exists() and filecmp.cmp(path, shared, shallow=False)):
            table.check_cache_dir(table.cache_dir())
            tmp = shared.with_suffix(f".tmp{os.getpid()}.npz")
            shutil.copy(path, tmp)
            tmp.replace(shared)
    return arrays, path, (root / "BUILT").exists(), cache


@pytest.fixture(scope="session")
def composite_g7(tmp_path_factory):
    """The composite set's grid-7 arrays, built with MJX's default (compact) rollout once per test run
    (fresh_build): real_table, the world and taxel tests, the rollout checks of test_glance_speed, and
    (through the hapticjax cache) every subprocess that loads the grid-7 table. One build instead of
    the four or five the modules made each on their own."""
    from hapticjax.world.objects import composite_set
    return fresh_build(tmp_path_factory, "composite-g7", composite_set(), FIXTURE_GRID)[0]


@pytest.fixture(scope="session")
def ham_g4(tmp_path_factory):
    """The HAM set's grid-4 arrays, built with MJX's default rollout once per test run (fresh_build):
    test_glance_speed checks them against the reference rollout, and test_experiments' HAM run loads
    them from the hapticjax cache."""
    from hapticjax.world.objects import load_object_set
    return fresh_build(tmp_path_factory, "ham-g4", load_object_set("ham"), 4)[0]


@pytest.fixture(scope="session")
def real_table(composite_g7):
    from hapticjax.table import table_from_arrays
    from hapticjax.world.objects import composite_set
    return table_from_arrays(composite_g7, composite_set(), FIXTURE_GRID)


# ------------------------------------------------------------------ the CLI in this process

def cli_in_process(*args, env: dict | None = None, cwd=None, timeout: int | None = None):
    """`hapticjax ARGS` run by cli.main in this process, as a subprocess.CompletedProcess (returncode,
    stdout, stderr): the environment variables in `env` and the working directory `cwd` set for the
    call and restored after it, argparse's SystemExit turned into the exit status; past `timeout`
    seconds (SIGALRM, main thread) it raises TimeoutError: a command that went on working instead of
    refusing. A fresh process costs ~5 s of Python and jax start on the 2-core CPU before the command
    does anything, most of a bad-input test; the tests that must see a real process (`python -m
    hapticjax.cli` and its exit status, a multi-device CLI, MuJoCo's GL chosen before mujoco loads)
    still start one."""
    import contextlib
    import io
    import signal
    import subprocess
    import threading

    from hapticjax import cli

    def too_long(*_):
        raise TimeoutError(f"hapticjax {' '.join(map(str, args))} ran past {timeout} s")

    argv = [str(a) for a in args]
    out, err = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as m:   # the variables and the directory, restored on exit
        for k, v in (env or {}).items():
            m.setenv(k, str(v))
        if cwd is not None:
            m.chdir(cwd)
        alarm = timeout is not None and threading.current_thread() is threading.main_thread()
        if alarm:
            previous = signal.signal(signal.SIGALRM, too_long)
            signal.alarm(timeout)
        try:
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                try:
                    code = cli.main(argv)
                except SystemExit as e:
                    code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        finally:
            if alarm:
                signal.alarm(0)
                signal.signal(signal.SIGALRM, previous)
    return subprocess.CompletedProcess(["hapticjax", *argv], code, out.getvalue(), err.getvalue())


# ------------------------------------------------------------------ one tiny trained run for the session

# The brief's tiny budget (grid 7, 2 epochs x 50 episodes, 40 pre-training sequences per object), 2 seeds
# (bench reads seed 0 and checks seed 1 differs) and three forced glances (replay's pictures get several
# glance columns and the GIF several frames). Pre-training sequences of lengths 1..2, as test_experiments'
# TINY: the pre-training programs are then the ones its runs compile (one compile, the rest cache hits).
TINY_RUN = dict(grid=7, epochs=2, episodes=50, batch_size=25, pretrain_sequences=40, seeds=2, min_glances=3)
TINY_RUN_PRETRAIN_MAX_LEN = 2


def shared_dir(tmp_path_factory, name: str) -> Path:
    """A directory every xdist worker of this run sees (the workers' common base temp), else this
    session's base temp."""
    base = tmp_path_factory.getbasetemp()
    return (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / name


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory, real_table):
    """A tiny trained run directory written by run_training as `hapticjax train` does, trained ONCE per
    test run (the first worker to ask trains it under a file lock; the others wait and read it). Tests
    only read it: copy it to change anything."""
    from hapticjax import run
    from hapticjax.config import make_config

    root = shared_dir(tmp_path_factory, "tiny-run")
    root.mkdir(parents=True, exist_ok=True)
    out = root / "run"
    with open(root / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (root / "DONE").exists():
            config = make_config(**TINY_RUN)
            config = dataclasses.replace(config, train=dataclasses.replace(config.train, eval_episodes=2,
                                                                           final_eval_episodes=2),
                                         pretrain=dataclasses.replace(config.pretrain,
                                                                      max_len=TINY_RUN_PRETRAIN_MAX_LEN))
            run.run_training(config, out, progress=False, table=real_table)
            (root / "DONE").write_text("")
    return out


# ------------------------------------------------------------------ one small mesh table for the session

YCB_PAIR = "ycb:007_tuna_fish_can,013_apple"
YCB_GRID = 5


@pytest.fixture(scope="session")
def ycb_pair_table(tmp_path_factory):
    """The tuna can and the apple at grid 5 (2 glance parameters), built with MJX once per test run
    (fresh_build): (objects, arrays, cache file, built in this run?, that fresh cache directory).
    test_ycb_sets and test_ycb_render read it; they share a worker (MODULE_GROUPS)."""
    from hapticjax.world.objects import load_object_set

    objects = load_object_set(YCB_PAIR)
    # LLVM level 0: its 50 glances compile longer than they run (the build, 2-core CPU, cold: 57.7 s at
    # level 1, 47.5 s at level 0; the (4, 4, 2) pair table's 64: 55.1 s and 55.7 s, kept at level 1)
    return (objects, *fresh_build(tmp_path_factory, "ycb-pair-g5", objects, YCB_GRID, llvm_level_0=True))


# ------------------------------------------------------------------ scheduling over xdist workers

# Modules by their cost (2-core CPU, 2026-12-16: the fresh-clone run's slowest tests and single-module
# runs after the compile savings, seconds of one worker): the most expensive go first, so the two workers
# end together instead of one starting a long module last. The multi-process modules lead: their
# subprocesses compile while the other worker runs in-process tests.
HEAVY_FIRST = ("test_multihost", "test_train", "test_parallel", "test_experiments", "test_ycb_sets",
               "test_ycb_render", "test_ycb_glance", "test_ycb_experiment", "test_run", "test_replay",
               "test_bench", "test_robust", "test_ycb", "test_stream", "test_networks", "test_table",
               "test_compile_cache", "test_tactile", "test_world", "test_glance_speed", "test_pretrain",
               "test_pretrain_noise", "test_render", "test_checkpoint", "test_bad_input", "test_api", "test_action_parts")
# The unit of scheduling over the workers (conftest's xdist scheduler below): one module, since its tests
# share compiled programs (through the cache) and module-scoped fixtures; a few modules together where
# they share more; single tests of test_experiments that share nothing with the rest of it.
MODULE_GROUPS = {"test_bench": "tiny_run", "test_replay": "tiny_run",          # conftest's tiny_run
                 "test_action_parts": "tiny_run",
                 "test_world": "world_table", "test_tactile": "world_table",   # the C MuJoCo checks of composite_g7
                 "test_ycb_sets": "ycb_pair", "test_ycb_render": "ycb_pair",   # conftest's ycb_pair_table
                 # the (4, 4, 2) pair table's programs: built once, then loaded by the others. test_glance_speed
                 # with them: in a fresh-clone run at 29acd0e a worker aborted in jax's compilation-cache
                 # write while test_glance_speed compiled them on a cold cache (not reproduced alone)
                 "test_ycb_glance": "ycb_442", "test_ycb_experiment": "ycb_442", "test_glance_speed": "ycb_442"}
ALONE = ("test_sweep_one_compiled_function_over_b_and_seeds",)
# Single tests that join another unit: test_experiments' HAM run and test_glance_speed's HAM check both
# read ham_g4 (the grid-4 HAM table, built once per run): in one worker the second finds it built
# instead of waiting on its lock while the other worker builds it.
TEST_UNITS = {"test_ham_single_glance_and_dynamic": "ycb_442"}


def work_unit(nodeid: str) -> str:
    """The scheduling unit of a test id ("tests/test_x.py::test_y[p]")."""
    path, _, name = nodeid.partition("::")
    module = Path(path).stem
    name = name.split("[")[0]
    if name in ALONE:
        return nodeid
    return TEST_UNITS.get(name, MODULE_GROUPS.get(module, module))


@pytest.hookimpl(optionalhook=True)      # optional: `pytest -p no:xdist` still runs the tests
def pytest_xdist_make_scheduler(config, log):
    """pytest-xdist (make test: -n auto): whole work units (`work_unit`) go to one worker, in collection
    order (--no-loadscope-reorder), the next unit to the first worker that runs low; a worker that
    crashes fails its test and the run goes on (tests/unit_scheduling.py). (xdist's own --dist
    loadgroup cannot be used: its group marks do not reach pytest 9's node ids.)"""
    from unit_scheduling import make_scheduler

    return make_scheduler(config, log, work_unit)


def pytest_collection_modifyitems(config, items):
    """Heavy modules first (`--no-loadscope-reorder` keeps this order)."""
    rank = {m: i for i, m in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda it: rank.get(it.module.__name__, len(rank)))


# ------------------------------------------------------------------ where a test's time goes (diagnostic)

_COMPILE_LOG = os.environ.get("HAPTICJAX_TEST_COMPILE_LOG")
_EVENTS = {"/jax/core/compile/jaxpr_trace_duration": "trace",
           "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
           "/jax/core/compile/backend_compile_duration": "compile"}
_spans: dict = {}
if _COMPILE_LOG:
    def _on_span(event, start, end, **_):
        name = _EVENTS.get(event)
        if name:
            _spans.setdefault(name, []).append((start, end))

    jax.monitoring.register_event_time_span_listener(_on_span)


def _union(spans) -> float:
    """Seconds covered by (start, end) spans that may nest (a jit traced inside another's trace)."""
    total, reach = 0.0, float("-inf")
    for start, end in sorted(spans):
        if end > reach:
            total += end - max(start, reach)
            reach = end
    return total


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """HAPTICJAX_TEST_COMPILE_LOG=FILE appends one JSON line per test to FILE: its wall time (setup,
    call and teardown) and the seconds this process spent tracing, lowering and compiling (XLA backend,
    persistent-cache loads included) programs in it, elapsed time with overlaps merged (a trace nested
    in another, or run.py's compile thread beside the pre-training, counts once); what a test's
    subprocesses spend is in its wall time only."""
    if not _COMPILE_LOG:
        yield
        return
    _spans.clear()
    start = time.perf_counter()
    yield
    row = dict(test=item.nodeid, wall=round(time.perf_counter() - start, 4),
               worker=os.environ.get("PYTEST_XDIST_WORKER", "main"),
               **{k: round(_union(v), 4) for k, v in _spans.items()})
    with open(_COMPILE_LOG, "a") as f:
        f.write(json.dumps(row) + "\n")
