"""Every code block of docs/torchrl_patterns.md runs as written, on the real simulators (issue 24.1).

The blocks run in order in one namespace, so the page is the test: an example that stops working
fails here. Slow: LIBERO, LIBERO-Plus and RoboCasa episodes with a tiny real NowWAM policy.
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


@pytest.mark.slow
def test_every_block_of_the_page_runs(robocasa_python):
    pytest.importorskip("liberoplus")
    namespace = {"robocasa_python": robocasa_python, "__name__": "torchrl_patterns_doc"}
    for i, block in enumerate(_blocks()):
        try:
            exec(compile(block, f"{DOC.name}[block {i}]", "exec"), namespace)
        except Exception as err:  # name the block that broke
            raise AssertionError(f"block {i} of {DOC} failed:\n{block}") from err
