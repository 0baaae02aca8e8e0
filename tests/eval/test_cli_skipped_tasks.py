"""``python -m nowwam.eval --benchmark liberoplus --runnable-only``: the table says per category what was skipped and why."""
import sys
from pathlib import Path

import pytest

from nowwam.eval.__main__ import main

sys.path.insert(0, str(Path(__file__).parent))


def test_runnable_only_table_names_the_skipped_tasks(tmp_path, capsys):
    pytest.importorskip("liberoplus")
    results = tmp_path / "r.jsonl"
    code = main(["--results", str(results), "--benchmark", "liberoplus", "--suites", "libero_goal",
                 "--categories", "light", "camera", "--limit", "1", "--runnable-only",
                 "--env-fn", "fake_env:cli_env_fn", "--no-progress", "--max-steps", "4"])
    assert code == 0
    table = (tmp_path / "success_table.txt").read_text()
    setup, skipped = table.splitlines()[:2]  # the header names the setup, then the caveats
    assert setup == "Setup: protocol custom (settle 10, max_steps 4) | precision n/a | instructions stripped"
    assert skipped.startswith("SKIPPED light: 279 of 279 tasks not run (missing files: scenes/lights/")
    assert "(279 skip)" in table
    assert "SKIPPED light" in capsys.readouterr().out
    assert len(results.read_text().splitlines()) == 1  # the skipped tasks are not episodes of the log
