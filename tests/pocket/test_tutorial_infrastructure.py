"""pocket/ and demos/ are tutorial infrastructure: marked so, and never imported by the library floors."""
import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2] / "nowwam"
LIBRARY = ("modules", "objectives", "data", "envs", "training", "eval")


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text())):  # function-level imports included
        if isinstance(node, ast.ImportFrom) and node.module:
            names.append(node.module)
            if node.module == "nowwam":
                names += [f"nowwam.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
    return names


def test_the_library_never_imports_the_tutorial_infrastructure():
    offenders = {}
    for package in LIBRARY:
        for path in sorted((ROOT / package).rglob("*.py")):
            bad = [n for n in _imports(path) if n.split(".")[:2] in (["nowwam", "pocket"], ["nowwam", "demos"])]
            if bad:
                offenders[str(path.relative_to(ROOT))] = bad
    assert not offenders, offenders


@pytest.mark.parametrize("module", ["nowwam.pocket", "nowwam.demos", "nowwam.demos.robocasa_smoke"])
def test_marked_as_tutorial_infrastructure(module):
    assert "Tutorial infrastructure, not part of the library API" in importlib.import_module(module).__doc__
