"""The simulator install has one source of truth: the [libero] extra of pyproject.toml."""
import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _extra(name: str) -> list[str]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"][name]


def _pip_lines(text: str) -> list[str]:
    joined = text.replace("\\\n", " ")
    return [line for line in joined.splitlines() if re.search(r"\bpip\"? install\b", line)]


def test_the_libero_extra_pins_what_the_simulator_stack_needs():
    pins = _extra("libero")
    assert any(p.replace(" ", "") == "pyarrow<24" for p in pins), pins  # pyarrow 24+ needs numpy 2
    assert any(p.replace(" ", "") == "numpy<2" for p in pins), pins


def test_docs_and_script_install_the_extra_and_repeat_no_pin():
    names = {re.split(r"[<>=!\[ ]", p, maxsplit=1)[0] for p in _extra("libero")}
    for path in (ROOT / "scripts" / "install_libero.sh", ROOT / "docs" / "envs.md"):
        lines = _pip_lines(path.read_text())
        assert lines, path
        for line in lines:
            assert "[libero" in line, f"{path.name}: {line.strip()!r} does not install the [libero] extra"
            repeated = [n for n in names if re.search(rf"(^|\s|'){re.escape(n)}[<>=']", line)]
            assert not repeated, f"{path.name} repeats pins of the extra: {repeated} in {line.strip()!r}"


def test_the_script_smoke_check_imports_the_data_readers():
    script = (ROOT / "scripts" / "install_libero.sh").read_text()
    smoke = script[script.index("<<'PY'"):]
    assert re.search(r"^import nowwam\.data\b", smoke, re.M), smoke
