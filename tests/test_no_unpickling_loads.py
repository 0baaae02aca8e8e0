"""No load path of the library, the tutorials, the benchmarks or the scripts can unpickle a file (issue 21.1).

An AST scan of every ``.py`` file under ``nowwam/``, ``tutorials/``,
``benchmarks/`` and ``scripts/``. It fails on any call that may unpickle what
it reads, naming the file and line:

* ``load_memmap`` (or ``TensorDict.load``) without ``allow_pickle=False``:
  tensordict unpickles a non-tensor entry's ``other.pickle`` by default;
* ``torch.load`` without ``weights_only=True``; ``torch.jit.load``,
  ``torch.hub.load``, ``torch.package``;
* ``pickle`` / ``dill`` / ``cloudpickle`` / ``joblib`` / ``shelve`` /
  ``marshal`` loads, ``pandas.read_pickle``, a ``pickle.Unpickler`` subclass;
* any ``allow_pickle=`` other than ``False`` (``np.load(..., allow_pickle=True)``);
* ``safe_globals`` with anything but :data:`nowwam.safe_load.NUMPY_ARRAY_GLOBALS`,
  and any ``add_safe_globals`` (a process-wide widening);
* ``torch.distributed.checkpoint``: the stock ``FileSystemReader`` (its
  ``.metadata`` is read with ``pickle.load``), a ``dcp.load`` /
  ``_load_state_dict`` without nowwam's ``SafeFileSystemReader`` and a ``Safe``
  planner (the default planner's ``load_bytes`` calls ``torch.load`` with
  ``weights_only=False``), the format converters;
* ``yaml.load`` without a safe loader, ``eval`` / ``exec``.

The few known-safe uses are allow-listed below, each with its reason; an
allow-list entry that no longer matches anything fails too, so the list
cannot go stale. The scanner itself is tested on snippets, so each rule can
fail.
"""
from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCANNED = ("nowwam", "tutorials", "benchmarks", "scripts")

#: (file relative to the repository, rule) -> why that use is safe.
ALLOWED: dict[tuple[str, str], str] = {
    ("nowwam/training/checkpoint_sharded.py", "pickle-unpickler"):
        "_MetadataUnpickler.find_class resolves only DCP's metadata classes and torch dtypes "
        "(tests/training: a crafted .metadata is refused without running)",
    ("nowwam/training/checkpoint_sharded.py", "dcp-filesystem-reader"):
        "defines SafeFileSystemReader, the FileSystemReader subclass whose read_metadata uses that unpickler",
}


def _kw(call: ast.Call, name: str) -> ast.expr | None:
    return next((k.value for k in call.keywords if k.arg == name), None)


def _is_const(node: ast.expr | None, value: object) -> bool:
    return isinstance(node, ast.Constant) and node.value is value


def _dotted(node: ast.expr) -> str:
    """``a.b.c`` for a Name / Attribute chain, ``""`` otherwise."""
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
        return ".".join(reversed(parts))
    return ""


_PICKLERS = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve", "marshal"}
_TENSORDICT_NAMES = {"TensorDict", "TensorDictBase", "tensordict", "LazyStackedTensorDict"}


def _call_findings(call: ast.Call) -> Iterator[tuple[str, str]]:
    name = _dotted(call.func)
    last = name.rpartition(".")[2] if name else (call.func.attr if isinstance(call.func, ast.Attribute) else "")
    head = name.partition(".")[0]
    allow_pickle = _kw(call, "allow_pickle")
    if allow_pickle is not None and not _is_const(allow_pickle, False):
        yield "allow-pickle", "allow_pickle= other than False"
    if last in ("load_memmap", "load_memmap_") or (last == "load" and head in _TENSORDICT_NAMES):
        if not _is_const(allow_pickle, False):
            yield "tensordict-load-memmap", f"{name or last}(...) without allow_pickle=False"
    if name in ("torch.load", "torch.serialization.load", "serialization.load"):
        if not _is_const(_kw(call, "weights_only"), True):
            yield "torch-load", "torch.load(...) without weights_only=True"
    if name in ("torch.jit.load", "jit.load", "torch.hub.load", "hub.load") or name.startswith("torch.package"):
        yield "torch-code-load", f"{name}(...) runs code from the file"
    if head in _PICKLERS and last in ("load", "loads", "Unpickler", "open"):
        yield "pickle-load", f"{name}(...)"
    if last == "read_pickle":
        yield "pickle-load", f"{name or last}(...)"
    if last == "add_safe_globals":
        yield "safe-globals", "add_safe_globals widens torch.load's allow-list for the whole process"
    if last == "safe_globals" and not (len(call.args) == 1 and _dotted(call.args[0]).endswith("NUMPY_ARRAY_GLOBALS")):
        yield "safe-globals", "safe_globals(...) with an allow-list other than NUMPY_ARRAY_GLOBALS"
    if name in ("dcp.load", "torch.distributed.checkpoint.load", "checkpoint.load", "dcp.load_state_dict") \
            or last == "_load_state_dict":
        reader, planner = _kw(call, "storage_reader"), _kw(call, "planner")
        safe_reader = isinstance(reader, ast.Call) and _dotted(reader.func).endswith("SafeFileSystemReader")
        safe_planner = isinstance(planner, ast.Call) and _dotted(planner.func).rpartition(".")[2].lstrip("_") \
            .startswith("Safe")
        if not (safe_reader and safe_planner):
            yield "dcp-load", f"{name}(...) without storage_reader=SafeFileSystemReader(...) and a Safe planner"
    if last in ("dcp_to_torch_save", "torch_save_to_dcp"):
        yield "dcp-load", f"{last}(...) loads with the stock reader"
    if name in ("yaml.load", "yaml.load_all"):
        loader = _kw(call, "Loader") or (call.args[1] if len(call.args) > 1 else None)
        if loader is None or "Safe" not in _dotted(loader):
            yield "yaml-load", f"{name}(...) without a SafeLoader"
    if name in ("yaml.unsafe_load", "yaml.full_load", "yaml.unsafe_load_all"):
        yield "yaml-load", f"{name}(...)"
    if name in ("eval", "exec"):
        yield "eval", f"{name}(...)"


def scan_source(source: str) -> list[tuple[int, str, str]]:
    """``(line, rule, what)`` for every load path in ``source`` that can unpickle."""
    found: list[tuple[int, str, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call):
            found += [(node.lineno, rule, what) for rule, what in _call_findings(node)]
        elif isinstance(node, ast.ClassDef):
            for base in node.bases:
                if _dotted(base).rpartition(".")[2] == "Unpickler":
                    found.append((node.lineno, "pickle-unpickler", f"class {node.name}({_dotted(base)})"))
        elif isinstance(node, ast.ImportFrom):
            module = node.module or ""
            for alias in node.names:
                if module.partition(".")[0] in _PICKLERS and alias.name in ("load", "loads", "Unpickler"):
                    found.append((node.lineno, "pickle-load", f"from {module} import {alias.name}"))
                if alias.name == "FileSystemReader":
                    found.append((node.lineno, "dcp-filesystem-reader", f"from {module} import FileSystemReader"))
        elif isinstance(node, ast.Attribute) and node.attr == "FileSystemReader":
            found.append((node.lineno, "dcp-filesystem-reader", _dotted(node) or "FileSystemReader"))
    return sorted(set(found))


def _files() -> Iterator[Path]:
    for top in SCANNED:
        if (REPO / top).is_dir():
            yield from sorted((REPO / top).rglob("*.py"))


def test_the_package_has_no_unpickling_load_path():
    offenders, used = [], set()
    files = list(_files())
    assert any(f.name == "memmap_storage.py" for f in files), "the scan must cover nowwam/data"
    for path in files:
        rel = path.relative_to(REPO).as_posix()
        lines = path.read_text(encoding="utf-8").splitlines()
        for line, rule, what in scan_source(path.read_text(encoding="utf-8")):
            if (rel, rule) in ALLOWED:
                used.add((rel, rule))
                continue
            offenders.append(f"{rel}:{line}: [{rule}] {what}: {lines[line - 1].strip()}")
    assert not offenders, "load paths that can unpickle a file:\n" + "\n".join(offenders)
    stale = sorted(set(ALLOWED) - used)
    assert not stale, f"allow-list entries that match nothing any more (remove them): {stale}"


@pytest.mark.parametrize("bad, rule", [
    ("TensorDict.load_memmap(path)", "tensordict-load-memmap"),
    ("td = x.load_memmap(path, allow_pickle=None)", "tensordict-load-memmap"),
    ("tensordict.load(path)", "tensordict-load-memmap"),
    ("torch.load(path)", "torch-load"),
    ("torch.load(path, weights_only=False)", "torch-load"),
    ("torch.load(path, weights_only=flag)", "torch-load"),
    ("torch.jit.load(path)", "torch-code-load"),
    ("torch.hub.load('a/b', 'm')", "torch-code-load"),
    ("pickle.load(f)", "pickle-load"),
    ("pickle.loads(b)", "pickle-load"),
    ("from pickle import loads", "pickle-load"),
    ("joblib.load(path)", "pickle-load"),
    ("import pandas as pd\npd.read_pickle(path)", "pickle-load"),
    ("class U(pickle.Unpickler):\n    pass", "pickle-unpickler"),
    ("np.load(path, allow_pickle=True)", "allow-pickle"),
    ("torch.serialization.add_safe_globals([object])", "safe-globals"),
    ("with torch.serialization.safe_globals([os.system]):\n    pass", "safe-globals"),
    ("from torch.distributed.checkpoint import FileSystemReader", "dcp-filesystem-reader"),
    ("dcp.load(sd, storage_reader=dcp.FileSystemReader(p))", "dcp-filesystem-reader"),
    ("dcp.load(sd, storage_reader=SafeFileSystemReader(p))", "dcp-load"),
    ("dcp.load(sd, storage_reader=SafeFileSystemReader(p), planner=DefaultLoadPlanner())", "dcp-load"),
    ("yaml.load(text)", "yaml-load"),
    ("eval(text)", "eval"),
])
def test_the_scanner_finds_each_unpickling_load(bad, rule):
    assert rule in {r for _, r, _ in scan_source(bad)}, scan_source(bad)


@pytest.mark.parametrize("good", [
    "TensorDict.load_memmap(path, allow_pickle=False)",
    "torch.load(path, map_location='cpu', weights_only=True)",
    "np.load(path)",
    "np.load(path, allow_pickle=False)",
    "with torch.serialization.safe_globals(NUMPY_ARRAY_GLOBALS):\n    torch.load(p, weights_only=True)",
    "dcp.load(sd, storage_reader=SafeFileSystemReader(p), planner=SafeLoadPlanner())",
    "yaml.load(text, Loader=yaml.SafeLoader)",
    "model.eval()",
    "json.loads(text)",
])
def test_the_scanner_passes_safe_loads(good):
    assert scan_source(good) == []
