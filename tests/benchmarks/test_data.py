"""Smoke test of benchmarks/data.py with a few frames."""
from bench_tables import table_rows  # first: puts benchmarks/ on sys.path
import data


def test_data_tables():
    text = data.run(frames=8, repeats=1, cache_items=4, real_vae=False)
    loader = table_rows(text, "| shape")
    assert [r[0] for r in loader] == ["tutorial", "authors"]
    assert all(float(r[4]) > 0 and r[-1].endswith("x") for r in loader)
    assert table_rows(text, "| cache")[0][1] == "4"


def test_frames_table():
    text = data.frames_table(episodes=2, length=4, sides=(32,), codecs=("libx264",), workers=(0,), batch=8, batches=1,
                             resized=16)
    rows = table_rows(text, "| dataset")
    assert [r[1] for r in rows][:3] == ["(a) memmap, source size", "(b) memmap, resized to 16", "(c) decode-on-read, 0 worker"]
    source, resized, decoded = (float(r[2]) for r in rows[:3])
    assert resized < source and decoded < source  # KiB per frame: smaller frames, and only the mp4
    assert all(float(r[3]) > 0 for r in rows)
