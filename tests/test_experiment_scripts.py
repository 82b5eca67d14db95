"""The experiment scripts' entry points: each gives jax one host device per core (as the CLI does), which
only works before jax is imported, i.e. before run_main (its imports bring jax in)."""

import ast
from pathlib import Path

import pytest

SCRIPTS = sorted(p for p in (Path(__file__).resolve().parents[1] / "experiments").glob("*.py")
                 if "sys.exit(run_main(" in p.read_text())


def _main_block(tree: ast.Module) -> list[ast.stmt]:
    for node in tree.body:
        if isinstance(node, ast.If) and ast.unparse(node.test).replace("'", '"') == '__name__ == "__main__"':
            return node.body
    raise AssertionError("no `if __name__ == \"__main__\":` block")


def _calls(stmts, name: str) -> list[int]:
    return [n.lineno for s in stmts for n in ast.walk(s)
            if isinstance(n, ast.Call) and getattr(n.func, "id", getattr(n.func, "attr", None)) == name]


def test_scripts_found():
    assert {"table3.py", "ycb.py", "action_parts.py", "sweep_b.py"} <= {p.name for p in SCRIPTS}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_cores_before_jax(script):
    block = _main_block(ast.parse(script.read_text()))
    cores, runs = _calls(block, "use_all_cpu_cores"), _calls(block, "run_main")
    assert cores and runs and max(cores) < min(runs), f"{script.name}: use_all_cpu_cores() must come before run_main"
