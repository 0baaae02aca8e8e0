"""The import rule of docs/architecture.md: each floor imports only the floors below it, and no module circles.

Every import counts, function-level ones included: a lazy import is still an arrow a reader
has to follow, and it is how the circles this test guards against crept in.
"""
from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "nowwam"

#: What each part of the package may import (besides itself and the floor-0 top-level modules).
#: Keep in step with the table in docs/architecture.md.
ALLOWED: dict[str, set[str]] = {
    "modules": set(),
    "objectives": {"modules"},
    "data": set(),
    "envs": set(),
    "policy_folder": {"modules", "data"},
    "training": {"modules", "objectives", "data", "envs", "policy_folder"},
    "eval": {"modules", "objectives", "data", "envs", "policy_folder"},
    "viz": {"modules", "objectives", "data", "envs", "policy_folder", "eval", "training"},
    # Tutorial infrastructure: may use the whole library; the library never imports it.
    "pocket": {"modules", "objectives", "data", "envs", "policy_folder", "training", "eval", "demos"},
    "demos": {"modules", "objectives", "data", "envs", "policy_folder", "training", "eval"},
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Every ``nowwam.*`` module named by an import in ``path`` (relative imports resolved)."""
    own = _module_name(path)
    package = own if path.name == "__init__.py" else own.rpartition(".")[0]
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)  # `from pkg import module`
        elif isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
    return {name for name in names if name == "nowwam" or name.startswith("nowwam.")}


def _graph() -> dict[str, set[str]]:
    files = sorted(PACKAGE.rglob("*.py"))
    modules = {_module_name(path) for path in files}
    graph = {}
    for path in files:
        targets = set()
        for name in _imports(path):
            while name not in modules and "." in name:  # `from nowwam.data import build_cache` -> nowwam.data
                name = name.rpartition(".")[0]
            if name in modules and name != _module_name(path):
                targets.add(name)
        graph[_module_name(path)] = targets
    return graph


def _part(module: str) -> str:
    """``nowwam.data.cache`` -> ``data``; a top-level module (``nowwam.keys``) is floor 0: ``""``."""
    parts = module.split(".")
    if len(parts) == 1:
        return "root"
    if len(parts) == 2 and not (PACKAGE / parts[1]).is_dir():
        return ""
    return parts[1]


def test_every_part_of_the_package_has_a_rule():
    parts = {path.name for path in PACKAGE.iterdir() if path.is_dir() and (path / "__init__.py").is_file()}
    assert parts <= set(ALLOWED), f"new subpackages need a floor in ALLOWED and docs/architecture.md: {parts - set(ALLOWED)}"


def test_each_floor_imports_only_the_floors_below_it():
    offenders = []
    for module, targets in _graph().items():
        part = _part(module)
        for target in targets:
            other = _part(target)
            if other in ("", part, "root"):
                if part == "" and other not in ("", "root"):
                    offenders.append(f"{module} -> {target} (floor 0 imports no subpackage)")
                continue
            if part in ("", "root") or other not in ALLOWED.get(part, set()):
                offenders.append(f"{module} -> {target}")
    assert not offenders, "imports against docs/architecture.md's rule:\n" + "\n".join(sorted(offenders))


def test_no_import_circle_between_modules():
    graph = _graph()
    # Package __init__ files re-export their children; an arrow child -> own package __init__ is the
    # usual `from nowwam.data import x` convenience and is reported as a circle only through other modules.
    for module in graph:
        if module.count("."):
            graph[module] = {t for t in graph[module] if not module.startswith(t + ".")}
    colour, stack, circles = {}, [], []

    def visit(node: str) -> None:
        colour[node] = "grey"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if colour.get(nxt) == "grey":
                circles.append(" -> ".join(stack[stack.index(nxt):] + [nxt]))
            elif nxt not in colour:
                visit(nxt)
        stack.pop()
        colour[node] = "black"

    for node in sorted(graph):
        if node not in colour:
            visit(node)
    assert not circles, "import circles:\n" + "\n".join(circles)
