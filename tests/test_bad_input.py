"""Bad input found by trying the commands: rejected up front with one line and exit status 2, nothing
written - an export path that cannot be written (before the table is built), and sizes past what a run
can hold (config bounds, so the library rejects them as well as the CLI)."""

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
from conftest import cli_in_process

from hapticjax.config import (GRID_LIMIT, N_MAX_LIMIT, PARALLEL_EPISODES_LIMIT, ConfigError, EnvConfig,
                              make_config)

ROOT = Path(__file__).resolve().parents[1]


def _process(*args, timeout=240):
    """`python -m hapticjax.cli ARGS` of this checkout in a fresh process; a timeout means it went on
    working instead of refusing."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-m", "hapticjax.cli", *args], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=ROOT)


def _cli(*args, timeout=240):
    """The CLI in this process (conftest.cli_in_process: the same refusal without a process start)."""
    return cli_in_process(*args, cwd=ROOT, timeout=timeout)


def _refused(r, needle):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert r.stdout == ""


def _root_cannot_write(directory: str) -> bool:
    try:
        tempfile.NamedTemporaryFile(dir=directory).close()
    except OSError:
        return True
    return False


def test_export_under_a_regular_file_exits_2_before_building(tmp_path):
    """In a real process: the exit status and the one line are what a shell sees."""
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a directory")
    r = _process("build-table", "--grid", "2", "--quiet", "--cache", str(tmp_path / "cache"),
             "--export", str(blocker / "x.npz"))
    _refused(r, "is not a directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]   # no cache dir, no table


@pytest.mark.skipif(not _root_cannot_write("/sys"), reason="/sys is writable here")
def test_export_to_an_unwritable_directory_exits_2_before_building(tmp_path):
    # /sys refuses new files even to root (a chmod-ed directory would not: the tests may run as root)
    r = _cli("build-table", "--grid", "2", "--quiet", "--cache", str(tmp_path / "cache"), "--export", "/sys/x.npz")
    _refused(r, "not writable")
    assert not (tmp_path / "cache").exists() and not Path("/sys/x.npz").exists()


def test_export_to_a_directory_exits_2(tmp_path):
    r = _cli("build-table", "--grid", "2", "--quiet", "--cache", str(tmp_path / "cache"), "--export", str(tmp_path))
    _refused(r, "is a directory")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args,needle", [
    (["--n-max", "100000"], f"n_max: must be an integer in 1..{N_MAX_LIMIT}"),
    (["--grid", "100000"], f"<= {GRID_LIMIT}"),
    (["--seeds", "100000"], "seeds x batch_size"),
    (["--pretrain-sequences", "100000000"], "sequences_per_object"),
    (["--eval-episodes", "0"], "eval_episodes"),
    (["--final-eval-episodes", "-3"], "final_eval_episodes"),
])
def test_train_sizes_past_the_bounds_exit_2_and_write_nothing(tmp_path, args, needle):
    r = _cli("train", "--grid", "7", *args, "--out", str(tmp_path / "run"), "--quiet")
    _refused(r, needle)
    assert not (tmp_path / "run").exists()


def test_build_table_and_bench_grid_bound(tmp_path):
    _refused(_cli("build-table", "--grid", str(GRID_LIMIT + 1), "--cache", str(tmp_path / "c")), "grid must be")
    _refused(_cli("bench", "--grid", "7", "--table-grid", "100000"), "grid must be")
    assert not (tmp_path / "c").exists()


def test_library_rejects_the_same_sizes():
    assert EnvConfig(n_max=N_MAX_LIMIT).n_max == N_MAX_LIMIT and EnvConfig(grid=GRID_LIMIT).grid == GRID_LIMIT
    for kwargs, match in [(dict(n_max=N_MAX_LIMIT + 1), "n_max"), (dict(grid=GRID_LIMIT + 1), "grid"),
                          (dict(batch_size=PARALLEL_EPISODES_LIMIT * 2, episodes=PARALLEL_EPISODES_LIMIT * 2),
                           "batch_size"),
                          (dict(seeds=PARALLEL_EPISODES_LIMIT // 25 + 1), "seeds x batch_size")]:
        with pytest.raises(ConfigError, match=match) as e:
            make_config(**kwargs)
        assert "\n" not in str(e.value)
    assert make_config(seeds=PARALLEL_EPISODES_LIMIT // 25).seeds == PARALLEL_EPISODES_LIMIT // 25
    from hapticjax.table import TableError, validate_grid
    with pytest.raises(TableError, match="grid"):
        validate_grid(GRID_LIMIT + 1)


def test_the_in_process_cli_restores_the_environment_and_the_directory(tmp_path, monkeypatch):
    """conftest.cli_in_process: argparse's exit is the exit status, the command's output is captured,
    and the variables and directory it set for the call are back as they were."""
    monkeypatch.delenv("HAPTICJAX_PROBE", raising=False)
    here = os.getcwd()
    r = cli_in_process("train", env={"HAPTICJAX_PROBE": "1"}, cwd=tmp_path)
    assert r.returncode == 2 and "required: --out" in r.stderr and r.stdout == ""
    assert "HAPTICJAX_PROBE" not in os.environ and os.getcwd() == here
    r = cli_in_process("optimal", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["expected_glances"] > 2.5
