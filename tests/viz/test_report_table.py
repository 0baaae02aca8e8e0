"""Issue 22 item 1: the report's success table is the harness's table (one formatting function); the
harness's table-plus-plots writer lives in viz (the evaluation floor does not import viz)."""
import json
import re

from nowwam.eval import format_table, success_table
from nowwam.viz import save_report, write_report


def _rec(key, category=None, error=None, success=False, suite="libero_goal"):
    return {"key": key, "suite": suite, "task": "t", "category": category, "seed": 0, "success": success,
            "steps": 3, "time_s": 0.0, "error": error}


def test_a_cell_whose_episodes_all_errored_renders(tmp_path):
    # before: TypeError (a None success rate formatted as a number) on these two records
    records = [_rec("a", "camera", error="MissingAssetsError: x"), _rec("b", "camera", error="MissingAssetsError: y")]
    run = tmp_path / "run"
    run.mkdir()
    (run / "eval_records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    page = write_report(run).read_text()
    html_rows = [re.findall(r"<t[dh]>(.*?)</t[dh]>", row)
                 for row in re.findall(r"<tr>(.*?)</tr>", page.split('class="success"')[1].split("</table>")[0])]
    text_rows = [[c.strip() for c in line.strip("|").split("|")]
                 for i, line in enumerate(format_table(success_table(records), markdown=True).splitlines()) if i != 1]
    assert html_rows == text_rows  # the same cells as the harness's own table
    assert "- (2 err)" in html_rows[1]


def test_the_harness_report_puts_plots_beside_the_table(tmp_path):
    records = [_rec("1", category="camera", success=True), _rec("2", category="noise", success=False),
               _rec("3", suite="libero_10", category="robot", error="crash", success=False)]
    save_report(records, tmp_path)
    for name in ("success_table.md", "success_table.json", "eval_success.png", "eval_episode_lengths.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    assert (tmp_path / "eval_success.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    save_report(records, tmp_path, name="success_table.shard-1-of-2")  # shards keep their plots apart
    assert (tmp_path / "eval_shard-1-of-2_success.png").exists()
