"""Smoke test of benchmarks/env.py on one tiny LIBERO env (slow: real simulator)."""
import pytest

pytest.importorskip("libero")

from bench_tables import table_rows  # noqa: E402  (first: puts benchmarks/ on sys.path)
import env as env_bench  # noqa: E402

pytestmark = pytest.mark.slow


def test_env_tables():
    text = env_bench.run(sizes=(32,), execute=2, blocks=1, workers=False, protocol=True, render_options=(False,))
    rows = table_rows(text, "| px")
    assert [(r[0], r[2]) for r in rows] == [("32", "off"), ("32", "on")]
    assert all(float(r[3]) > 0 for r in rows)
    protocol = table_rows(text, "| setting")
    assert len(protocol) == 2 and all(r[1] == "10030" for r in protocol)


def test_floor_table_measures_the_step_against_the_bare_physics_side_by_side():
    text, results = env_bench.floor_table(repeats=2, steps=24, read_every=12, image_size=32)
    rows = table_rows(text, "| repeat")
    assert [r[0] for r in rows] == ["1", "2"] and len(results) == 2
    for row, r in zip(rows, results):
        # the library's step holds its renders (2 cameras, one read per 12 steps), the bare step none
        assert 0 < r["renders"] < r["library"] and r["bare"] > 0 and r["bare_renders"] > 0
        assert row[6] == f"{r['library'] / r['bare']:.2f}x"
        assert row[7] == f"{(r['library'] - r['renders']) / r['bare']:.2f}x"
        assert row[8] == f"{r['library'] / (r['bare'] + r['bare_renders']):.2f}x"
    assert "Ratio to physics" in text and "without the renders" in text and "to physics + bare renders" in text
