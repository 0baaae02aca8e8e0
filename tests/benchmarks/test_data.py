"""Smoke test of benchmarks/data.py with a few frames."""
from bench_tables import table_rows  # first: puts benchmarks/ on sys.path
import data


def test_data_tables():
    text = data.run(frames=8, repeats=1, cache_items=4, real_vae=False)
    loader = table_rows(text, "| shape")
    assert [r[0] for r in loader] == ["tutorial", "authors"]
    assert all(float(r[4]) > 0 and r[-1].endswith("x") for r in loader)
    assert table_rows(text, "| cache")[0][1] == "4"
