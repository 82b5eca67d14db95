"""The test run's xdist scheduler (tests/unit_scheduling.py) on a tiny project of its own: units stay on
one worker, and a worker that dies mid-unit fails that one test once while the rest of its unit runs on
a replacement and the run finishes. (`project(..., base=True)` puts xdist's own LoadScopeScheduling in
its place, for a check by hand: there every replacement runs the crashing test again, nine crash
reports for one test.)"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

TESTS = Path(__file__).resolve().parent

CONFTEST = f"""
import sys
sys.path.insert(0, {str(TESTS)!r})
from unit_scheduling import make_scheduler
from xdist.scheduler import LoadScopeScheduling

def unit(nodeid):
    return "ab" if nodeid.startswith(("test_a.py", "test_b.py")) else nodeid.split("::")[0]

def pytest_xdist_make_scheduler(config, log):
    if {{base}}:
        class Plain(LoadScopeScheduling):
            def _split_scope(self, nodeid):
                return unit(nodeid)
        return Plain(config, log)
    return make_scheduler(config, log, unit)
"""

WORKER = "import os\n\ndef _w(name):\n    open(name + '.' + os.environ['PYTEST_XDIST_WORKER'], 'w').close()\n\n"


def project(tmp_path: Path, base: bool) -> Path:
    (tmp_path / "conftest.py").write_text(CONFTEST.format(base=base))
    (tmp_path / "test_a.py").write_text(WORKER + textwrap.dedent("""
        def test_a1(): _w('a1')
        def test_a2(): _w('a2')
        def test_a3(): _w('a3')
    """))
    (tmp_path / "test_b.py").write_text(WORKER + textwrap.dedent("""
        def test_b1(): _w('b1')
    """))
    (tmp_path / "test_crash.py").write_text(WORKER + textwrap.dedent("""
        def test_c1(): _w('c1')
        def test_c2(): _w('c2'); os.abort()
        def test_c3(): _w('c3')
        def test_c4(): _w('c4')
    """))
    return tmp_path


def run(root: Path, timeout: float = 120):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTEST", "JAX_"))}
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "2", "-p", "no:cacheprovider",
                           "--no-loadscope-reorder"], cwd=root, env=env,
                          capture_output=True, text=True, timeout=timeout)


def ran_on(root: Path) -> dict[str, str]:
    return {p.stem: p.suffix[1:] for p in root.glob("[abc][0-9].gw*")}


def test_a_crashed_worker_fails_its_test_and_the_run_finishes(tmp_path):
    root = project(tmp_path, base=False)
    p = run(root)
    out = p.stdout + p.stderr
    assert p.returncode == 1, out[-3000:]
    assert "crashed while running 'test_crash.py::test_c2'" in out, out[-3000:]
    assert "1 failed, 7 passed" in out, out[-3000:]
    where = ran_on(root)
    assert set(where) == {"a1", "a2", "a3", "b1", "c1", "c2", "c3", "c4"}
    assert len({where[t] for t in ("a1", "a2", "a3", "b1")}) == 1       # one unit, one worker
    assert where["c3"] != where["c2"]                                   # the rest ran on a replacement

