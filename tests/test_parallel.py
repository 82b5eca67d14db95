"""Data parallelism: the same training on 1 and on 4 (forced) CPU devices gives the same metrics, and
the 4-device program really is partitioned (it holds the gradient all-reduce)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_XLA_FLAGS

def train_metrics() -> dict:
    """The training of each config below (train_fn compiled once, what tr.train runs) on this process's
    devices: its metrics, and whether its program holds an all-reduce."""
    import jax
    import jax.numpy as jnp
    from conftest import make_fixture_table

    from hapticjax.config import Config, PretrainConfig, TrainConfig
    from hapticjax.train import make_train
    table = make_fixture_table()
    out = {"devices": jax.device_count()}
    configs = {
        # test_train's SMALL: on one device the very program test_train compiles (its cache entry is loaded)
        "episodes": Config(pretrain=PretrainConfig(sequences_per_object=40, max_len=2, batch_size=39),
                           train=TrainConfig(epochs=2, episodes=40, batch_size=20)),
        "stream": Config(pretrain=PretrainConfig(sequences_per_object=16, max_len=2, batch_size=26),
                         train=TrainConfig(epochs=2, episodes=64, batch_size=32, rollout="stream", stream_steps=16)),
    }
    for mode, cfg in configs.items():
        tr = make_train(cfg, table)
        key, b = jax.random.PRNGKey(0), jnp.float32(0.25)
        compiled = jax.jit(tr.train_fn).lower(key, b, table).compile()
        _, m = compiled(key, b, table)
        out[mode] = {"metrics": {k: np.asarray(v, np.float64).tolist() for k, v in m.items()},
                     "all_reduce": "all-reduce" in compiled.as_text()}
    return out


SCRIPT = r"""
import json, os, sys
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=%d"
sys.path.insert(0, %r)
import jax
jax.config.update("jax_platforms", "cpu")
from test_parallel import train_metrics
print("RESULT" + json.dumps(train_metrics()))
"""


def run_on(devices: int) -> dict:
    tests = str(Path(__file__).parent)
    env = dict(os.environ)
    env["XLA_FLAGS"] = TEST_XLA_FLAGS   # the device count is the script's own
    p = subprocess.run([sys.executable, "-c", SCRIPT % (devices, tests)], capture_output=True, text=True,
                       env=env, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    line = [l for l in p.stdout.splitlines() if l.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT"):])


@pytest.fixture(scope="module")
def runs():
    """The configs on 4 forced devices (a subprocess) and on this test process's one device. 4 devices
    first: by the time the 1-device run compiles, test_train (scheduled before this module, conftest's
    HEAVY_FIRST) has usually put the episodes program into the compilation cache."""
    import jax
    four = run_on(4)
    assert jax.device_count() == 1
    return {4: four, 1: train_metrics()}


@pytest.mark.parametrize("mode", ["episodes", "stream"])
def test_four_devices_equal_one(mode, runs):
    one, four = runs[1], runs[4]
    assert one["devices"] == 1 and four["devices"] == 4
    assert not one[mode]["all_reduce"] and four[mode]["all_reduce"]
    for k in ("accuracy", "glances", "reward", "loss", "episodes"):
        np.testing.assert_allclose(four[mode]["metrics"][k], one[mode]["metrics"][k], rtol=2e-3, atol=2e-4,
                                   err_msg=k)


TWO_DEVICES = r"""
import dataclasses, json, logging, os, sys
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
sys.path.insert(0, %r)
import jax
jax.config.update("jax_platforms", "cpu")
jax.config.update("jax_log_compiles", True)
from conftest import make_fixture_table
from hapticjax.config import Config, PretrainConfig, TrainConfig
from hapticjax import run as R
names = []
class Count(logging.Handler):
    def emit(self, record):
        msg = record.getMessage()
        if msg.startswith("Compiling "):
            names.append(msg.split(" ")[1])
logging.getLogger("jax").addHandler(Count())
table = make_fixture_table()
cfg = Config(pretrain=PretrainConfig(sequences_per_object=16, max_len=2, batch_size=26),
             train=TrainConfig(epochs=4, episodes=64, batch_size=32, eval_episodes=2, final_eval_episodes=4),
             seeds=2, checkpoint_every=2)
out = sys.argv[1]
full = R.run_training(cfg, out + "/full", progress=False, table=table)
compiled = list(names)          # the programs the first run of this process compiled
def kill_at_3(line):
    if line["epoch"] == 3:
        raise KeyboardInterrupt
try:
    R.run_training(cfg, out + "/part", progress=False, table=table, on_epoch=kill_at_3)
except KeyboardInterrupt:
    pass
epochs = []
resumed = R.run_training(cfg, out + "/part", resume=True, progress=False, table=table,
                         on_epoch=lambda line: epochs.append(line["epoch"]))
names.clear()                   # a batch that does not split over the 2 devices: the run stays on one
one = R.run_training(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, epochs=2, episodes=50, batch_size=25)),
                     out + "/one", progress=False, table=table)
print("RESULT" + json.dumps({"devices": jax.device_count(), "full": full, "resumed": resumed,
                             "resumed_epochs": epochs, "compiled": compiled, "compiled_one_device": list(names)}))
"""


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory):
    """One process on 2 forced CPU devices (the CLI uses one per CPU core): a 4-epoch run with the
    programs it compiles counted, then the same run killed after epoch 3 and resumed from its epoch-2
    checkpoint."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = TEST_XLA_FLAGS   # the device count is the script's own
    p = subprocess.run([sys.executable, "-c", TWO_DEVICES % str(Path(__file__).parent),
                        str(tmp_path_factory.mktemp("two_devices"))],
                       capture_output=True, text=True, env=env, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads([l for l in p.stdout.splitlines() if l.startswith("RESULT")][-1][len("RESULT"):])


def test_resume_on_two_devices(two_devices):
    """A run resumed from its checkpoint on several devices trains on and ends as the uninterrupted run:
    restored arrays committed to one device used to clash with the batch's sharding constraint over the
    mesh ("incompatible devices for jitted computation")."""
    out = two_devices
    assert out["devices"] == 2
    assert out["resumed_epochs"] == [3, 4]      # really resumed from the epoch-2 checkpoint
    assert out["resumed"] == out["full"]


def test_each_program_compiles_once_on_two_devices(two_devices):
    """On several devices the run's state is replicated from the start: the first epoch's inputs used to
    be single-device arrays and the second's replicated ones, so the epoch and the evaluation compiled
    twice (epoch 2 of a tiny 2-device CPU run took 21.7 s, epoch 3 0.14 s)."""
    names = two_devices["compiled"]
    epoch = [n for n in names if "epoch" in n]
    evaluate = [n for n in names if "evaluate" in n]
    assert len(epoch) == 1, names
    assert len(evaluate) == 2, names      # the per-epoch evaluation and the final one (more episodes;
                                          # with as many episodes they are one program, test_train)


def test_a_run_on_one_of_two_devices_compiles_each_program_once(two_devices):
    """A run that stays on one device (batch 25) on 2 devices: its epoch and evaluations compile once
    each, the epoch and both evaluations in a thread during pre-training (run.compile_epoch_programs,
    which must lower them exactly as the run calls them). The final evaluation compiled twice: the best
    parameters, picked with a reward that the per-epoch evaluation's output had spread over both
    devices, took that sharding, the last parameters not."""
    names = two_devices["compiled_one_device"]
    assert len([n for n in names if "epoch" in n]) == 1, names
    assert len([n for n in names if "evaluate" in n]) == 2, names


def test_a_batch_that_does_not_split_stays_on_one_device():
    """Replicated over devices it cannot split, every device computed the whole batch: the CLI's default
    (batch 25 on the 2-core CPU's 2 host devices) trained a trained run's epoch in 1.30 s instead of
    0.95 s on one device. run_training spreads a run only where the batch splits, or across processes."""
    from hapticjax.parallel import spreads
    assert not spreads(25, devices=2, processes=1)
    assert not spreads(25, devices=1, processes=1)
    assert not spreads(24, devices=1, processes=1)
    assert spreads(24, devices=2, processes=1) and spreads(32, devices=4, processes=1)
    assert not spreads(30, devices=4, processes=1)
    assert spreads(24, devices=2, processes=2)
