"""Library code logs (logging.getLogger); only command-line entry points (``main()``, ``__main__.py``) print."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2] / "nowwam"
#: scripts that run BY PATH in another interpreter (the simulator's), where stderr is the channel to the parent
BY_PATH = {"envs/bridge/worker.py", "envs/robocasa/_assets.py", "envs/robocasa/_sim.py"}


def _prints_outside_main(path: Path) -> list[int]:
    tree = ast.parse(path.read_text())
    found = []

    def visit(node, in_main: bool):
        for child in ast.iter_child_nodes(node):
            inside = in_main or (isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)) and child.name == "main")
            if (isinstance(child, ast.Call) and isinstance(child.func, ast.Name) and child.func.id == "print"
                    and not inside):
                found.append(child.lineno)
            visit(child, inside)

    visit(tree, False)
    return found


def test_no_print_in_library_code():
    offenders = {}
    for path in sorted(ROOT.rglob("*.py")):
        rel = str(path.relative_to(ROOT))
        if path.name != "__main__.py" and rel not in BY_PATH and (lines := _prints_outside_main(path)):
            offenders[rel] = lines
    assert not offenders, f"print() outside a main(): use logging.getLogger(__name__) ({offenders})"


def test_pocket_build_lines_are_logged_and_shown_without_a_logging_config(capsys):
    import io
    import logging

    from nowwam.pocket.build import _log, _log_line
    from nowwam.progress import shown

    out = io.StringIO()
    propagate = _log.propagate
    _log.propagate = False  # as in a program without logging configured (pytest configures some)
    try:
        with shown(_log, stream=out, fmt="[pocket] %(message)s"):
            _log_line("rendering pretraining frames")
            _log_line("warning: the VAE stopped at its cap")
    finally:
        _log.propagate = propagate
    assert out.getvalue().splitlines() == ["[pocket] rendering pretraining frames",
                                           "[pocket] warning: the VAE stopped at its cap"]
    assert _log.level == logging.NOTSET and not _log.handlers  # nothing left behind
