"""Smoke test of benchmarks/inference.py at the tiny shape."""
from bench_tables import table_rows  # first: puts benchmarks/ on sys.path
import inference


def test_inference_tables():
    text = inference.run("tiny", eval_batch=2, warmup=0, repeats=1, compile=False)
    breakdown = table_rows(text, "| batch")
    assert [r[0] for r in breakdown] == ["1", "2"] and all(float(c) > 0 for r in breakdown for c in r[1:])
    kv = table_rows(text, "| head")
    assert [r[0] for r in kv] == ["regression (1 step)", "flow 4 steps", "flow 10 steps"]
    assert table_rows(text, "| actor")[0][0] == "eager"
