"""Every code block of docs/torchrl_patterns.md runs as written, on the real simulators (issue 24.1).

The first block builds the policy; each later block runs after it in a fresh namespace, one test per
block, so the page is the test (an example that stops working fails here, by its block) and the
sections run side by side under ``pytest -n``. Slow: LIBERO, LIBERO-Plus and RoboCasa episodes with a
tiny real NowWAM policy.
"""
import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[2] / "docs" / "torchrl_patterns.md"


def _blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)


def test_the_page_has_one_block_per_pattern():
    text = "\n".join(_blocks())
    for pattern in ("env.rollout(", "Collector(", "MultiSyncCollector(", "ParallelEnv(", "make_liberoplus_env(",
                    "make_robocasa_env("):
        assert pattern in text, pattern
    assert len(_blocks()) >= 7  # the policy, then one block per pattern


def _run_block(i: int, namespace: dict) -> None:
    block = _blocks()[i]
    try:
        exec(compile(block, f"{DOC.name}[block {i}]", "exec"), namespace)
    except Exception as err:  # name the block that broke
        raise AssertionError(f"block {i} of {DOC} failed:\n{block}") from err


@pytest.mark.slow
@pytest.mark.parametrize("i", range(1, len(_blocks())))
def test_each_block_of_the_page_runs_after_the_policy_block(i, request):
    text = _blocks()[i]
    if "liberoplus" in text:
        pytest.importorskip("liberoplus")
    namespace = {"__name__": "torchrl_patterns_doc"}
    if "robocasa_python" in text:  # the RoboCasa interpreter, built once per session (tests/conftest.py)
        namespace["robocasa_python"] = request.getfixturevalue("robocasa_python")
    _run_block(0, namespace)
    _run_block(i, namespace)
