"""Beyond one machine: two processes joined by jax.distributed (loopback, CPU collectives over gloo), one
device each, train as one process does. The episode batch is split between them (each holds half of a
rollout's episodes), the metrics and parameters equal a single-process reference within float
tolerance, only process 0 writes the run directory, and a resume restores on process 0 and hands the
state to process 1."""

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_XLA_FLAGS

ROOT = str(Path(__file__).parent.parent)
TIMEOUT_S = 900

WORKER = r"""
import json, os, sys
from pathlib import Path
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1"
import jax, jax.numpy as jnp
jax.config.update("jax_platforms", "cpu")
from hapticjax import compile_cache, parallel
joined = parallel.initialize_distributed(timeout_s=120)
compile_cache.enable(os.environ["XLA_CACHE"])
from hapticjax import env as env_lib, run, train
from hapticjax.config import Config, PretrainConfig, TrainConfig
from hapticjax.table import load_or_build_table
table = load_or_build_table("composite", 7, progress=False, directory=Path(os.environ["TABLE_CACHE"]))
cfg = Config(pretrain=PretrainConfig(sequences_per_object=16, max_len=2, batch_size=26),
             train=TrainConfig(epochs=2, episodes=48, batch_size=24, eval_episodes=2, final_eval_episodes=2))
out = sys.argv[1]
lines = []
report = run.run_training(cfg, out, progress=False, table=table, on_epoch=lines.append)
resumed = run.run_training(cfg, out, resume=True, progress=False, table=table)
# Where the episodes of one rollout live: the batch axis of a sharded rollout's output.
tr = train.make_train(cfg, table)
params, _ = jax.jit(tr.fresh_params_fn)(jax.random.PRNGKey(0), table)
env_params = env_lib.make_params(cfg.env, 0.25)
reward = jax.jit(lambda p, k, t: train.rollout(tr.model, p, k, env_params, t, 24, cfg.env.horizon).reward)(
    params, jax.random.PRNGKey(1), table)
print("RESULT" + json.dumps(dict(
    joined=joined, process=jax.process_index(), processes=jax.process_count(), devices=jax.device_count(),
    episodes_here=reward.addressable_shards[0].data.shape[1], episodes=reward.shape[1],
    lines=lines, report=report, resumed=resumed)))
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def base_env(tmp: Path, table_cache: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HAPTICJAX_", "JAX_", "XLA_", "SLURM_"))}
    env.update(PYTHONPATH=ROOT, TABLE_CACHE=str(table_cache), XLA_CACHE=str(tmp / "xla"), HAPTICJAX_CACHE=str(tmp),
               XLA_FLAGS=TEST_XLA_FLAGS)   # the device count is the worker's own
    return env


def result(stdout: str) -> dict:
    return json.loads([l for l in stdout.splitlines() if l.startswith("RESULT")][-1][len("RESULT"):])


@pytest.fixture(scope="module")
def runs(tmp_path_factory, composite_g7):
    """Two processes on loopback and a single-process reference (one device), the same tiny run; they
    load the grid-7 table from the hapticjax cache (conftest's composite_g7 put it there)."""
    from hapticjax.table import cache_dir
    tmp = tmp_path_factory.mktemp("multihost")
    address = f"127.0.0.1:{free_port()}"
    procs = []
    for pid in range(2):
        env = dict(base_env(tmp / "mh", cache_dir()), HAPTICJAX_COORDINATOR=address, HAPTICJAX_NUM_PROCESSES="2",
                   HAPTICJAX_PROCESS_ID=str(pid))
        # Each process gets its own --out: process 1 must leave its own untouched.
        procs.append(subprocess.Popen([sys.executable, "-c", WORKER, str(tmp / f"out{pid}")], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    ref = subprocess.Popen([sys.executable, "-c", WORKER, str(tmp / "ref")], env=base_env(tmp / "ref_cache", cache_dir()),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    outs = []
    try:
        for p in (*procs, ref):
            stdout, stderr = p.communicate(timeout=TIMEOUT_S)
            assert p.returncode == 0, stderr[-3000:]
            outs.append(result(stdout))
    finally:
        for p in (*procs, ref):
            if p.poll() is None:
                p.kill()   # SIGKILL: jax's preemption notifier swallows SIGTERM
    return dict(tmp=tmp, p0=outs[0], p1=outs[1], ref=outs[2])


def params_of(run_dir: Path):
    import orbax.checkpoint as ocp
    mngr = ocp.CheckpointManager(run_dir.absolute() / "checkpoints")
    state = mngr.restore(mngr.latest_step(), args=ocp.args.StandardRestore())
    return state["train"]["params"], state["best_params"]


def test_two_processes_share_the_batch(runs):
    p0, p1, ref = runs["p0"], runs["p1"], runs["ref"]
    assert (p0["joined"], p0["process"], p0["processes"], p0["devices"]) == (True, 0, 2, 2)
    assert (p1["joined"], p1["process"], p1["processes"], p1["devices"]) == (True, 1, 2, 2)
    assert (ref["joined"], ref["processes"], ref["devices"]) == (False, 1, 1)
    assert p0["episodes"] == p1["episodes"] == 24
    assert p0["episodes_here"] == p1["episodes_here"] == 12 and ref["episodes_here"] == 24


def test_same_metrics_as_one_process(runs):
    p0, p1, ref = runs["p0"], runs["p1"], runs["ref"]
    untimed = lambda lines: [{k: v for k, v in l.items() if k not in ("seconds", "episodes_per_s")} for l in lines]
    assert untimed(p0["lines"]) == untimed(p1["lines"]) and p0["report"] == p1["report"]   # one result everywhere
    assert len(p0["lines"]) == len(ref["lines"]) == 2
    for mine, theirs in zip(p0["lines"], ref["lines"]):
        for group in ("train", "deterministic", "stochastic"):
            for k, v in theirs[group].items():
                np.testing.assert_allclose(mine[group][k], v, rtol=2e-3, atol=2e-4, err_msg=f"{group}.{k}")
    for k in ("accuracy", "avg_glances", "avg_reward"):
        np.testing.assert_allclose(p0["report"][k], ref["report"][k], rtol=2e-3, atol=2e-4, err_msg=k)
        np.testing.assert_allclose(p0["report"]["final_epoch"][k], ref["report"]["final_epoch"][k],
                                   rtol=2e-3, atol=2e-4, err_msg=k)


def test_same_parameters_as_one_process(runs):
    import jax
    mine, theirs = params_of(runs["tmp"] / "out0"), params_of(runs["tmp"] / "ref")
    assert jax.tree.structure(mine) == jax.tree.structure(theirs)
    for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(theirs)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3, atol=1e-5)
    checksum = lambda t: sum(float(np.abs(np.asarray(x, np.float64)).sum()) for x in jax.tree.leaves(t))
    np.testing.assert_allclose(checksum(mine), checksum(theirs), rtol=1e-5)


def test_only_process_zero_writes(runs):
    tmp = runs["tmp"]
    assert not (tmp / "out1").exists()
    assert {p.name for p in (tmp / "out0").iterdir()} >= {"config.json", "metrics.jsonl", "eval.json",
                                                         "pretrain.json", "checkpoints"}
    assert len((tmp / "out0" / "metrics.jsonl").read_text().splitlines()) == 2


def test_resume_hands_the_state_to_every_process(runs):
    """A resume of the finished run (restored on process 0 alone) evaluates the same parameters everywhere."""
    for r in ("p0", "p1", "ref"):
        assert runs[r]["resumed"] == runs[r]["report"], r


def test_the_compile_cache_is_shared(runs):
    """Process 0 writes the persistent compilation cache (jax's rule in a multi-process run); both read it."""
    assert any((runs["tmp"] / "mh" / "xla").iterdir())


@pytest.mark.parametrize("env, message", [
    ({"HAPTICJAX_COORDINATOR": "127.0.0.1:1234"}, "missing HAPTICJAX_NUM_PROCESSES, HAPTICJAX_PROCESS_ID"),
    ({"HAPTICJAX_COORDINATOR": "127.0.0.1:1234", "HAPTICJAX_NUM_PROCESSES": "2", "HAPTICJAX_PROCESS_ID": "2"},
     "must lie in [0, HAPTICJAX_NUM_PROCESSES=2)"),
    ({"HAPTICJAX_COORDINATOR": "127.0.0.1:1234", "HAPTICJAX_NUM_PROCESSES": "two", "HAPTICJAX_PROCESS_ID": "0"},
     "must be integers"),
    ({"HAPTICJAX_COORDINATOR": "localhost", "HAPTICJAX_NUM_PROCESSES": "2", "HAPTICJAX_PROCESS_ID": "0"},
     "HOST:PORT"),
])
def test_bad_distributed_env(env, message):
    from hapticjax.parallel import DistributedConfigError, distributed_options
    with pytest.raises(DistributedConfigError, match=re.escape(message)):
        distributed_options(env)


def test_distributed_options():
    from hapticjax.parallel import distributed_options
    assert distributed_options({}) is None
    assert distributed_options({"HAPTICJAX_COORDINATOR": "10.0.0.1:8476", "HAPTICJAX_NUM_PROCESSES": "4",
                                "HAPTICJAX_PROCESS_ID": "3"}) == dict(coordinator_address="10.0.0.1:8476",
                                                                      num_processes=4, process_id=3)
    assert distributed_options({"HAPTICJAX_COORDINATOR": "h:1", "HAPTICJAX_NUM_PROCESSES": "1",
                                "HAPTICJAX_PROCESS_ID": "0"}) is None
    assert distributed_options({"JAX_COORDINATOR_ADDRESS": "h:1"}) == {}
    assert distributed_options({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "8"}) == {}
    assert distributed_options({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "1"}) is None


def test_cli_bad_distributed_env(tmp_path):
    """`hapticjax train` with an incomplete HAPTICJAX_* set: one line, exit 2, nothing written."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HAPTICJAX_", "JAX_COORD", "SLURM_"))}
    env.update(PYTHONPATH=ROOT, HAPTICJAX_CACHE=str(tmp_path / "cache"), HAPTICJAX_COORDINATOR="127.0.0.1:1")
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "hapticjax.cli", "train", "--grid", "7", "--out", str(out)],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "HAPTICJAX_NUM_PROCESSES" in p.stderr, p.stderr
    assert not out.exists() and not (tmp_path / "cache").exists()


def test_importing_the_library_leaves_distributed_init_possible():
    """jax.distributed.initialize must come before any jax computation: importing hapticjax (cli, run
    and everything they pull in) computes nothing. policy.py used to compute a constant with jnp at
    import time, which made the CLI's initialize fail ("must be called before any JAX computations").
    Nor does importing them import MJX (world/mjx_import.py: ~1.5 s of every command's start, most of
    which never build a table)."""
    code = ("import sys, jax; from hapticjax import cli, run, evaluate, bench, replay, render, api; "
            "assert 'mujoco.mjx' not in sys.modules, 'MJX imported'; "
            f"jax.distributed.initialize(coordinator_address='127.0.0.1:{free_port()}', num_processes=1, "
            "process_id=0, initialization_timeout=60); print('OK', jax.process_count())")
    env = {k: v for k, v in os.environ.items() if not k.startswith(("HAPTICJAX_", "JAX_COORD", "SLURM_"))}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env=dict(env, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu"))
    assert p.returncode == 0 and "OK 1" in p.stdout, p.stderr[-2000:]
