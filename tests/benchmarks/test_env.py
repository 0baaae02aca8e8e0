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
