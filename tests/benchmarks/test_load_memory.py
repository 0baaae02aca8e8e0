"""Smoke test of benchmarks/load_memory.py at a tiny width: both paths load the same tensors."""
from bench_tables import table_rows  # first: puts benchmarks/ on sys.path
import load_memory


def test_load_memory_table_shows_the_same_tensors_both_ways():
    text = load_memory.run(("flux2",), width=64)
    rows = table_rows(text, "| model")
    assert [(r[1], r[2]) for r in rows] == [(label, dtype) for label, _, dtype in load_memory.PATHS]
    by_dtype = {}
    for row in rows:
        by_dtype.setdefault(row[2], set()).add(row[-1])
    assert all(len(digests) == 1 for digests in by_dtype.values())  # old and new: the same tensors
    assert float(rows[1][5]) < float(rows[1][7])  # kept < full
