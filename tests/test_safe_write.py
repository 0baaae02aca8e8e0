"""atomic_write / open_append never write through a planted symlink, and a crash leaves the old file."""
import os

import pytest

from nowwam.safe_write import (
    UnsafePathError,
    atomic_write,
    create_temp_beside,
    make_temp_dir_beside,
    open_append,
    refuse_folder_link,
    resolve_inside,
)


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


@pytest.mark.parametrize("mask", [0o022, 0o002, 0o077])
def test_written_files_get_the_mode_open_gives_under_the_umask(tmp_path, umask, mask):
    # issue "policies and runs as users keep and share them", item 4: mkstemp made every file 0600
    umask(mask)
    with open(tmp_path / "by_open.txt", "w") as stream:
        stream.write("x")
    atomic_write(tmp_path / "table.md", "| a |")
    with open_append(tmp_path / "records.jsonl") as stream:
        stream.write("{}\n")
    want = 0o666 & ~mask
    assert os.stat(tmp_path / "by_open.txt").st_mode & 0o777 == want  # what the library must match
    assert os.stat(tmp_path / "table.md").st_mode & 0o777 == want
    assert os.stat(tmp_path / "records.jsonl").st_mode & 0o777 == want


def test_temp_folders_get_the_mode_mkdir_gives_and_temp_names_are_unique(tmp_path, umask):
    umask(0o002)
    folders = {make_temp_dir_beside(tmp_path / "step_1.dcp") for _ in range(20)}
    assert len(folders) == 20
    assert {os.stat(f).st_mode & 0o777 for f in folders} == {0o775}
    fd, tmp = create_temp_beside(tmp_path / "a.pt")
    os.close(fd)
    assert os.stat(tmp).st_mode & 0o777 == 0o664 and tmp.name.startswith(".a.pt.") and tmp.suffix == ".tmp"


def test_an_output_folder_linked_out_of_its_parent_is_refused(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    run = tmp_path / "run"
    run.mkdir()
    (run / "plots").symlink_to(outside, target_is_directory=True)
    (run / "plots_v2").mkdir()
    (run / "alias").symlink_to(run / "plots_v2", target_is_directory=True)
    with pytest.raises(UnsafePathError, match="plots.*symlink"):
        refuse_folder_link(run / "plots")
    assert refuse_folder_link(run / "alias") == run / "alias"  # a link within the same folder is fine
    assert refuse_folder_link(run / "new") == run / "new"
