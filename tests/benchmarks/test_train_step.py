"""Smoke test of benchmarks/train_step.py at the tiny shape."""
from bench_tables import table_rows  # first: puts benchmarks/ on sys.path
import train_step


def test_train_step_table_has_every_variant_and_ratios():
    table = train_step.run("tiny", batch=1, warmup=1, repeats=1, variants=["nowwam", "future", "no_visual_loss"])
    rows = table_rows(table, "| variant")
    assert [r[0] for r in rows] == ["nowwam", "future", "no_visual_loss"]
    assert rows[0][3] == "1.00x" and rows[0][7] == "1.00x"  # ratios are against NowWAM
    assert int(rows[1][1]) == 2 * int(rows[0][1])  # the future target doubles the visual tokens
    # the second stream's activations are really saved for backward
    assert float(rows[1][6]) > float(rows[0][6]) > 0
