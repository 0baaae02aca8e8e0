"""The gymnasium ids as docs/envs.md shows them, run in fresh interpreters; gymnasium is a declared
dependency (issue 9)."""
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import gymnasium
import pytest
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "envs.md"
SECTION = "## Through gymnasium"


def _blocks() -> list[str]:
    text = DOC.read_text()
    assert SECTION in text, f"{DOC} has no {SECTION!r} section"
    section = text.split(SECTION, 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


def test_the_section_shows_both_ids_and_the_import_free_form():
    blocks = _blocks()
    assert len(blocks) == 2
    assert '"nowwam.envs.gymnasium_api:nowwam/LIBERO-v0"' in blocks[0] and "import nowwam" not in blocks[0]
    assert '"nowwam/LIBERO-v0"' in blocks[1] and '"nowwam/LIBERO-Plus-v0"' in blocks[1]


def test_gymnasium_is_a_declared_dependency_the_installed_one_meets():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    reqs = [Requirement(d) for d in deps if Requirement(d).name == "gymnasium"]
    assert len(reqs) == 1, deps
    assert reqs[0].specifier.contains(gymnasium.__version__), (reqs[0], gymnasium.__version__)
    assert not reqs[0].specifier.contains("0.29.1")  # the API nowwam.envs.gymnasium_api and LIBERO use is 1.x


@pytest.mark.slow
@pytest.mark.parametrize("index", [0, 1])
def test_each_block_runs_in_a_fresh_interpreter(index):
    if index == 1:
        pytest.importorskip("liberoplus")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    block = _blocks()[index]
    done = subprocess.run([sys.executable, "-c", block], capture_output=True, text=True, env=env, timeout=300,
                          cwd=ROOT)
    assert done.returncode == 0, f"block {index} of {DOC} failed:\n{block}\n{done.stderr[-3000:]}"
