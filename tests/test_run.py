"""End to end on the real (MJX, grid 7) table: the run directory, resume, NaN handling, bad configs."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from hapticjax import run as R
from hapticjax.config import Config, ConfigError, EnvConfig, PretrainConfig, TrainConfig, make_config
from hapticjax.train import epoch_key, split_run_key

# One config for every run of this module (2 seeds: the seeds test reads them; the others do not mind):
# run.py keeps a config's compiled functions for the process, so after the first run each further run of
# TINY only executes (a few seconds) instead of compiling (a minute and more on the 2-core CPU). Its
# pre-training (40 sequences of 1..2 glances per object, 2 seeds) is conftest's tiny_run's and
# test_experiments': those programs compile once per test run (the compilation cache has the rest).
TINY = Config(env=EnvConfig(grid=7), pretrain=PretrainConfig(sequences_per_object=40, max_len=2),
              train=TrainConfig(epochs=4, episodes=60, batch_size=30, eval_episodes=2, final_eval_episodes=4),
              checkpoint_every=2, seeds=2)
TIMING = ("seconds", "episodes_per_s")


def lines(path):
    out = []
    for l in (path / "metrics.jsonl").read_text().splitlines():
        d = json.loads(l)
        for k in TIMING:
            d.pop(k)
        out.append(d)
    return out


def test_run_outputs_and_resume_equals_uninterrupted(tmp_path, real_table):
    full = R.run_training(TINY, tmp_path / "full", progress=False)     # loads the table itself
    d = tmp_path / "full"
    for name in ("config.json", "pretrain.json", "metrics.jsonl", "eval.json"):
        assert (d / name).exists(), name
    assert Config.load(d / "config.json") == TINY
    # TensorBoard events (tensorboardX is in the dev extra): one scalar per metric and epoch
    events = list((d / "tb").glob("events.out.tfevents*"))
    assert len(events) == 1 and b"deterministic/accuracy" in events[0].read_bytes()
    assert b"episodes_per_s" in events[0].read_bytes()
    assert sorted(p.name for p in (d / "checkpoints").iterdir() if p.name.isdigit()) == ["2", "4"]
    assert [l["epoch"] for l in lines(d)] == [1, 2, 3, 4]
    ev = json.loads((d / "eval.json").read_text())
    assert ev == json.loads(json.dumps(full))
    for k in ("accuracy", "avg_glances", "avg_reward", "per_object", "stochastic"):
        assert k in ev
    assert len(ev["per_object"]) == 13 and 0.0 <= ev["accuracy"] <= 1.0
    assert 1.0 <= ev["avg_glances"] <= 10.0   # at least one glance is forced, at most N_max
    # the table it trained on, named as build-table names it
    from hapticjax.table import table_digest  # noqa: PLC0415
    assert ev["table"]["digest"] == table_digest(real_table.pressure, real_table.pose)
    assert table_digest(real_table.pressure, real_table.pose * 1.0001) != ev["table"]["digest"]
    table = R.format_results(ev)
    assert "accuracy" in table and f"{100 * ev['accuracy']:.2f}%" in table

    # interrupted after epoch 3 (last checkpoint: epoch 2), then resumed
    part = tmp_path / "part"
    def kill_at_3(line):
        if line["epoch"] == 3:
            raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        R.run_training(TINY, part, progress=False, table=real_table, on_epoch=kill_at_3)
    assert len(lines(part)) == 3
    with pytest.raises(R.RunDirError, match="--resume"):
        R.run_training(TINY, part, progress=False, table=real_table)
    with pytest.raises(R.RunDirError, match="differ"):
        R.run_training(Config(env=EnvConfig(grid=7, b=0.5), pretrain=TINY.pretrain, train=TINY.train,
                              checkpoint_every=2), part, resume=True, progress=False, table=real_table)
    # a resume on another table (a rebuilt one, a mesh set's other engine) is refused, the run untouched
    assert json.loads((part / "table.json").read_text())["digest"] == ev["table"]["digest"]
    other = real_table.replace(pressure=real_table.pressure * 1.0001)
    before = {p.name: p.stat().st_mtime_ns for p in part.iterdir()}
    with pytest.raises(R.RunDirError, match=f"trained on the table with digest {ev['table']['digest']}"):
        R.run_training(TINY, part, resume=True, progress=False, table=other)
    assert {p.name: p.stat().st_mtime_ns for p in part.iterdir()} == before
    (part / "table.json").unlink()        # as a run started before table.json existed: recorded at the resume
    resumed = R.run_training(TINY, part, resume=True, progress=False, table=real_table)
    assert json.loads((part / "table.json").read_text())["digest"] == ev["table"]["digest"]
    assert lines(part) == lines(d)
    assert resumed == full


def test_two_seeds_in_one_run(tmp_path, real_table):
    cfg = TINY
    assert cfg.seeds == 2
    ev = R.run_training(cfg, tmp_path / "s", progress=False, table=real_table)
    assert len(ev["seeds"]) == 2
    line = json.loads((tmp_path / "s" / "metrics.jsonl").read_text().splitlines()[0])
    assert len(line["per_seed"]["accuracy"]) == 2
    assert ev["accuracy"] == pytest.approx(np.mean([s["accuracy"] for s in ev["seeds"]]))


def test_pretrain_cache_is_shared_and_changes_nothing(tmp_path, real_table, monkeypatch):
    """Table III's modes of one model share a pre-training: the cached parameters are the very same, so
    a run that loads them ends exactly like one that pre-trained; another seed is another entry."""
    cfg = TINY
    assert cfg.seeds == 2
    cache = tmp_path / "cache"
    plain = R.run_training(cfg, tmp_path / "plain", progress=False, table=real_table)
    first = R.run_training(cfg, tmp_path / "first", progress=False, table=real_table, pretrain_cache=cache)
    assert len(list(cache.glob("pretrain-*.msgpack"))) == 1 and first == plain

    def no_pretraining(*a, **k):
        raise AssertionError("pre-trained again although the cache holds this pre-training")
    with monkeypatch.context() as m:
        m.setattr(R, "run_host_loop", no_pretraining)
        # another mode of the same model: test_experiments' table3 N = 1 run (its programs compile once)
        fixed = Config(env=EnvConfig(grid=7, fixed_n=1), pretrain=cfg.pretrain,
                       train=TrainConfig(epochs=2, episodes=50, batch_size=25, eval_episodes=2, final_eval_episodes=2),
                       seeds=2, checkpoint_every=1)
        R.run_training(fixed, tmp_path / "fixed", progress=False, table=real_table, pretrain_cache=cache)
        again = R.run_training(cfg, tmp_path / "again", progress=False, table=real_table, pretrain_cache=cache)
    assert again == plain
    assert (tmp_path / "again" / "pretrain.json").read_text() == (tmp_path / "plain" / "pretrain.json").read_text()
    assert lines(tmp_path / "again") == lines(tmp_path / "plain")
    # a truncated or foreign cache file is pre-trained over, not fatal
    entry = next(cache.glob("pretrain-*.msgpack"))
    entry.write_bytes(b"\x00 not msgpack")
    broken = R.run_training(cfg, tmp_path / "broken", progress=False, table=real_table, pretrain_cache=cache)
    assert broken == plain and entry.stat().st_size > 100
    other = Config(env=cfg.env, pretrain=cfg.pretrain, train=cfg.train, seeds=2, seed=5)
    assert R.pretrain_key(other, real_table) != R.pretrain_key(cfg, real_table)
    assert R.pretrain_key(fixed, real_table) == R.pretrain_key(cfg, real_table)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, real_table, monkeypatch):
    """Poison seed 0's loss of epoch 3 only (recognised by its key, as the compiled epoch is the same
    every epoch), after the compiled epoch (TINY's own, so nothing compiles again): the run must stop
    there with NonFiniteLossError and keep the epoch-2 checkpoint."""
    k_train = split_run_key(jax.random.PRNGKey(TINY.seed))[1]
    poisoned_key = np.asarray(epoch_key(k_train, 2))
    real_programs = R._programs
    def poisoned_programs(config, table, multi):
        trainer, fresh, epoch, evaluate, final = real_programs(config, table, multi)
        def epoch_v(state, keys, b, table):      # keys [seeds, 2]
            state, m = epoch(state, keys, b, table)
            bad = np.all(np.asarray(keys) == poisoned_key, axis=-1)
            loss = np.where(bad, np.nan, np.asarray(m["loss"]))
            return state, dict(m, loss=loss, loss_finite=np.isfinite(loss))
        return trainer, fresh, epoch_v, evaluate, final
    monkeypatch.setattr(R, "_programs", poisoned_programs)
    cfg = dataclasses.replace(TINY, checkpoint_every=1)
    with pytest.raises(R.NonFiniteLossError, match="non-finite loss in epoch 3.*epoch 2"):
        R.run_training(cfg, tmp_path / "n", progress=False, table=real_table)
    assert len(lines(tmp_path / "n")) == 2
    steps = sorted(int(p.name) for p in (tmp_path / "n" / "checkpoints").iterdir() if p.name.isdigit())
    assert steps[-1] == 2


@pytest.mark.parametrize("kwargs, match", [
    (dict(b=1.0), "b: must lie in the open interval"),
    (dict(b=0.0), "b: must lie"),
    (dict(n_max=0), "n_max"),
    (dict(seq="gru"), "unknown sequence model 'gru'"),
    (dict(objects="nonsense"), "objects: unknown object set"),
    (dict(fixed_n=5, n_max=4), "fixed_n: 5 glances contradicts n_max = 4"),
    (dict(epochs=0), "epochs"),
    (dict(episodes=0), "episodes"),
    (dict(episodes=1000, batch_size=30), "multiple of batch_size"),
    (dict(seeds=0), "seeds"),
    (dict(pretrain_max_len=0), "min_len/max_len: need 1 <= min_len <= max_len, got 1, 0"),
    (dict(bogus=1), "unknown option 'bogus'"),
    (dict(sigma_min=0.5), "sigma_min: 0.5 must be below the initial sigma"),
    (dict(glance_entropy_coef=-1.0), "glance_entropy_coef: must be >= 0"),
    (dict(glance_entropy_cap=0.0), "glance_entropy_cap: must be > 0"),
])
def test_bad_configs_raise_config_error_with_one_line(kwargs, match):
    with pytest.raises(ConfigError, match=match) as e:
        make_config(**kwargs)
    assert "\n" not in str(e.value)


def test_config_json_round_trip_and_flat_names(tmp_path):
    cfg = make_config(seq="transformer", objects="composite", b=0.3, n_max=8, epochs=5, episodes=100, seed=4,
                      seeds=3, fixed_n=None)
    assert cfg.model.seq == "transformer" and cfg.env.b == 0.3 and cfg.train.episodes == 100 and cfg.seeds == 3
    assert Config.from_json(cfg.to_json()) == cfg
    explore = make_config(sigma_min=0.1, state_sigma=True, glance_entropy_coef=0.02, glance_entropy_cap=0.4)
    assert (explore.model.sigma_min, explore.model.state_sigma) == (0.1, True)
    assert (explore.train.glance_entropy_coef, explore.train.glance_entropy_cap) == (0.02, 0.4)
    assert Config.from_json(explore.to_json()) == explore
    # a config.json written before a TrainConfig field existed loads with that older behaviour
    old = json.loads(cfg.to_json())
    for k in ("lr_final", "policy_trunk_grad", "barrier_coef"):
        del old["train"][k]
    legacy = Config.from_dict(old)
    assert (legacy.train.lr_final, legacy.train.policy_trunk_grad, legacy.train.barrier_coef) == (1.0, True, 0.0)
    assert legacy != cfg and Config.from_dict(json.loads(cfg.to_json())) == cfg
    cfg.save(tmp_path / "c.json")
    assert Config.load(tmp_path / "c.json") == cfg
    with pytest.raises(ConfigError, match="unknown field 'nope'"):
        Config.from_dict({"env": {"nope": 1}})
    with pytest.raises(ConfigError, match="not valid JSON"):
        Config.from_json("{")
    assert EnvConfig(fixed_n=3).horizon == 3 and EnvConfig().horizon == 10


def test_runs_that_differ_only_in_b_share_their_programs(fixture_table):
    """b and the b curriculum are arguments of the programs (b_at runs on the host), so runs of another
    b or curriculum reuse this process's jitted programs instead of tracing them again (test_robust's
    b-curriculum test runs three); anything the programs hold as a constant still gets its own."""
    base = make_config(grid=7, epochs=2, episodes=20, batch_size=10)
    other_b = dataclasses.replace(base, env=dataclasses.replace(base.env, b=0.75),
                                  train=dataclasses.replace(base.train, b_start=0.05, b_ramp=0.25))
    other_lr = dataclasses.replace(base, train=dataclasses.replace(base.train, lr=base.train.lr * 2))
    programs = R._programs(base, fixture_table, False)
    assert R._programs(other_b, fixture_table, False) is programs
    assert R._programs(other_lr, fixture_table, False) is not programs
