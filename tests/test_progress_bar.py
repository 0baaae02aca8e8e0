"""Progress on a terminal is a tqdm bar; in a log file it is whole lines at a sane interval (issue 33.4)."""
from __future__ import annotations

import io

import pytest

from nowwam import progress_bar as progress_bar_module
from nowwam.progress_bar import LineProgress, progress_bar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_file_gets_whole_lines_never_carriage_returns():
    out = io.StringIO()
    bar = progress_bar(total=1000, desc="train", unit="step", stream=out)
    for _ in range(1000):
        bar.update(1)
        bar.set_postfix(loss="0.1234", refresh=False)
    bar.close()
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    # one line per 10 % (fast loop: the 30 s interval never fires) and the closing line
    assert len(lines) == 11, lines
    assert lines[0].startswith("train: 100/1000 step (10%)") and lines[-1].startswith("train: done, 1000/1000 step")
    assert all("loss=0.1234" in line for line in lines)


def test_the_time_interval_prints_between_share_boundaries(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(progress_bar_module.time, "monotonic", lambda: now[0])
    out = io.StringIO()
    bar = LineProgress(total=10_000, desc="eval", unit="episode", stream=out, every_s=30.0)
    for _ in range(5):  # 5 units, 31 s apart: far below 10 % but past the interval each time
        now[0] += 31.0
        bar.update(1)
    assert len(out.getvalue().splitlines()) == 5
    assert "ETA" in out.getvalue().splitlines()[-1]


def test_a_terminal_gets_tqdm():
    from tqdm.auto import tqdm

    bar = progress_bar(total=3, desc="x", stream=_Terminal())
    try:
        assert isinstance(bar, tqdm)
    finally:
        bar.close()


def test_disabled_prints_nothing_and_close_is_once():
    out = io.StringIO()
    bar = progress_bar(total=3, desc="x", stream=out, disable=True)
    bar.update(3)
    bar.close()
    assert out.getvalue() == ""
    bar = progress_bar(total=3, desc="x", stream=out)
    bar.close()
    bar.close()
    assert len(out.getvalue().splitlines()) == 1


def test_a_resumed_count_starts_at_its_initial_value():
    out = io.StringIO()
    bar = progress_bar(total=10, desc="cache", unit="item", initial=5, stream=out)
    bar.update(1)
    bar.close()
    assert out.getvalue().splitlines()[0].startswith("cache: 6/10 item (60%)")


@pytest.mark.parametrize("kw", [{"every_s": 0}, {"every_fraction": 0}, {"every_fraction": 1.5}])
def test_bad_intervals_are_refused_by_name(kw):
    with pytest.raises(ValueError, match="every_s must be > 0 and every_fraction"):
        LineProgress(total=3, **kw)


def test_the_cache_line_names_its_key_without_machine_paths(tmp_path, capsys):
    import torch

    from nowwam.data.cache import build_cache

    encoder_id = f"Flux2LatentEncoder:{tmp_path}/stack/vae@1234abcd"
    build_cache(tmp_path / "c", torch.arange(8.0).unsqueeze(-1), lambda x: x * 2, cache_id=encoder_id,
                dataset_fingerprint="fp", batch_size=4, progress=True)
    err = capsys.readouterr().err
    assert "caching Flux2LatentEncoder_vae_1234abcd" in err, err
    assert str(tmp_path) not in err and "\r" not in err


def test_iterating_counts_each_item_and_closes():
    out = io.StringIO()
    assert list(progress_bar(range(4), desc="demos", stream=out, every_fraction=0.5)) == [0, 1, 2, 3]
    assert [line.split(" [")[0].split(" in ")[0] for line in out.getvalue().splitlines()] == [
        "demos: 2/4 it (50%)", "demos: 4/4 it (100%)", "demos: done, 4/4 it"]
    with pytest.raises(TypeError, match="nothing to iterate"):
        iter(LineProgress(total=3)).__next__()
