"""Issue 22 item 1: the evaluation floor imports neither viz nor training (not even inside a function)."""
import ast
from pathlib import Path

import pytest

EVAL = Path(__file__).parents[2] / "nowwam" / "eval"


def _imports(path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            yield node.module


@pytest.mark.parametrize("path", sorted(EVAL.rglob("*.py")), ids=lambda p: p.name)
def test_eval_imports_no_higher_floor(path):
    bad = [m for m in _imports(path) if m.split(".")[:2] in (["nowwam", "viz"], ["nowwam", "training"])]
    assert not bad, f"{path.name} imports {bad}"
