"""Issue 24 item 4 (second half) and issue 25 item 5: ``python -m nowwam.eval --init-states 10-12`` picks
episodes by init state; ``--protocol long`` selects NowWAM's settle steps and step limits (``authors``, its old name, still works)."""
import sys
from pathlib import Path

import pytest

from nowwam.eval import read_records
from nowwam.eval.__main__ import main
from nowwam.eval.cli import expand_init_states, init_state_ranges, parse_init_states
from nowwam.eval.protocol import EVAL_PROTOCOLS

sys.path.insert(0, str(Path(__file__).parent))

BASE = ["--suites", "libero_goal", "--task-ids", "0", "--env-fn", "fake_env:cli_env_fn", "--no-progress"]


def test_init_states_pick_the_episodes(tmp_path):
    results = tmp_path / "r.jsonl"
    assert main(["--results", str(results), *BASE, "--init-states", "10-12", "20", "--max-steps", "6"]) == 0
    assert [r["episode"] for r in read_records(results)] == [10, 11, 12, 20]
    assert parse_init_states("3,7-8") == [3, 7, 8]


@pytest.mark.parametrize("flags, message", [
    (["--init-states", "12-10"], "--init-states"),
    (["--init-states", "x"], "--init-states"),
    (["--init-states", "48-50"], "0..49"),
    (["--init-states", "1", "--episodes", "3"], "--episodes or --init-states"),
    (["--benchmark", "liberoplus", "--init-states", "1"], "--init-states"),
])
def test_bad_init_states_are_refused_by_name(tmp_path, capsys, flags, message):
    with pytest.raises(SystemExit) as exit_info:
        main(["--results", str(tmp_path / "r.jsonl"), *BASE, *flags])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "r.jsonl").exists()


def test_protocol_long_sets_settle_steps_and_step_limits(tmp_path, capsys):
    results = tmp_path / "r.jsonl"
    assert main(["--results", str(results), *BASE, "--episodes", "1", "--protocol", "long"]) == 0
    options = read_records(results)[0]["setup"]["env_options"]
    assert options["settle_steps"] == EVAL_PROTOCOLS["long"]["settle_steps"] == 30
    assert options["max_steps"] == "long"
    old = tmp_path / "old.jsonl"
    with pytest.warns(FutureWarning, match="'authors' is a deprecated name; use 'long'"):
        assert main(["--results", str(old), *BASE, "--episodes", "1", "--protocol", "authors"]) == 0
    assert read_records(old)[0]["setup"]["env_options"] == options
    # explicit flags override the protocol's values; without --protocol the defaults are the standard ones
    other = tmp_path / "o.jsonl"
    assert main(["--results", str(other), *BASE, "--episodes", "1", "--protocol", "authors", "--settle-steps", "5"]) == 0
    assert read_records(other)[0]["setup"]["env_options"]["settle_steps"] == 5
    plain = tmp_path / "p.jsonl"
    assert main(["--results", str(plain), *BASE, "--episodes", "1"]) == 0
    assert read_records(plain)[0]["setup"]["env_options"] == {**options, "settle_steps": 10, "max_steps": "standard"}
    with pytest.raises(SystemExit):
        main(["--results", str(plain), *BASE, "--protocol", "fast"])
    assert "invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize("flags, message", [
    (["--init-states", "0-999999999"],
     "--init-states 0-999999999: LIBERO stores 50 init states per task (0..49)"),
    (["--init-states", "3", "40-999999999", "7"],
     "--init-states 40-999999999: LIBERO stores 50 init states per task (0..49)"),
    (["--benchmark", "liberoplus", "--init-states", "0-999999999"],
     "--init-states does not apply to --benchmark liberoplus"),
    (["--benchmark", "robocasa", "--init-states", "0-999999999"],
     "--init-states 0-999999999: 1000000000 RoboCasa episodes per task, more than 10000"),
    (["--benchmark", "robocasa", "--init-states", "5-10", "99999999999999"],
     "--init-states 99999999999999: RoboCasa episode seeds are 0..2147483647"),
])
def test_a_range_beyond_the_benchmarks_count_is_refused_before_it_is_listed(tmp_path, capsys, flags, message):
    """Issue "Policies and runs as users keep and share them", item 5: 0-999999999 ended in a MemoryError."""
    with pytest.raises(SystemExit) as exit_info:
        main(["--results", str(tmp_path / "r.jsonl"), *BASE, *flags])
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_robocasa_counts_distinct_episodes_and_allows_seeds_past_the_protocols_50():
    ranges = [init_state_ranges("0-9999"), init_state_ranges("0-9999,60")]  # 10 000 distinct: allowed
    assert len(expand_init_states(ranges, "robocasa")) == 10_000
    assert parse_init_states("70-71", "robocasa") == [70, 71]
