"""atomic_write / open_append never write through a planted symlink, and a crash leaves the old file."""
import os

import pytest

from nowwam.safe_write import UnsafePathError, atomic_write, open_append, resolve_inside


def test_a_link_out_of_the_folder_is_refused_and_the_victim_untouched(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    run = tmp_path / "run"
    run.mkdir()
    (run / "report.html").symlink_to(victim)
    with pytest.raises(UnsafePathError, match="symlink"):
        atomic_write(run / "report.html", "<html>")
    assert victim.read_text() == "precious"


def test_a_planted_fixed_temp_name_is_not_used(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    for name in (".out.json.tmp", "out.json.tmp"):
        (tmp_path / name).symlink_to(victim)
    atomic_write(tmp_path / "out.json", "{}")
    assert (tmp_path / "out.json").read_text() == "{}" and victim.read_text() == "precious"


def test_a_link_inside_the_root_is_replaced_not_followed(tmp_path):
    (tmp_path / "real.txt").write_text("old")
    (tmp_path / "alias.txt").symlink_to(tmp_path / "real.txt")
    atomic_write(tmp_path / "alias.txt", "new")
    assert not (tmp_path / "alias.txt").is_symlink() and (tmp_path / "real.txt").read_text() == "old"


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    target = tmp_path / "table.json"
    target.write_text("old")

    def boom(*_):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(os, "fsync", boom)
    with pytest.raises(OSError, match="table.json"):
        atomic_write(target, "new")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.json"]


def test_append_refuses_a_symlink(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("precious")
    (tmp_path / "records.jsonl").symlink_to(victim)
    with pytest.raises(UnsafePathError):
        open_append(tmp_path / "records.jsonl")
    assert victim.read_text() == "precious"


def test_resolve_inside_refuses_links_and_dotdot(tmp_path):
    (tmp_path / "plots").mkdir()
    (tmp_path / "plots" / "a.png").symlink_to("/etc/hostname")
    with pytest.raises(UnsafePathError):
        resolve_inside("plots/a.png", tmp_path)
    with pytest.raises(UnsafePathError):
        resolve_inside("../x", tmp_path)
