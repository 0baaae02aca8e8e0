"""The envs do not depend on the evaluation harness (issue 12 item 20: envs/liberoplus.py <-> eval/tasks.py cycle)."""
import ast
from pathlib import Path

ENVS = Path(__file__).resolve().parents[2] / "nowwam" / "envs"


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names.append(node.module)
        elif isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
    return names


def test_no_module_of_nowwam_envs_imports_the_harness():
    offenders = {
        str(path.relative_to(ENVS)): [name for name in _imports(path) if name == "nowwam.eval" or name.startswith("nowwam.eval.")]
        for path in sorted(ENVS.rglob("*.py"))
    }
    offenders = {k: v for k, v in offenders.items() if v}
    assert not offenders, f"nowwam.envs must not import nowwam.eval (function-level imports included): {offenders}"
