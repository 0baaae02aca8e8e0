"""train_libero.py refuses flags that cannot work by name, before data work, and leaves no empty folders (issue 12).

Fast paths only: every run here stops before training (no simulator episode, no tutorial end to end).
"""
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
from data_helpers import make_episode, write_lerobot  # noqa: E402


@pytest.fixture(scope="module")
def tutorial(train_libero):
    return train_libero


def _main(tutorial, monkeypatch, tmp_path, *argv) -> str:
    monkeypatch.setattr(sys, "argv", ["train_libero.py", "--cache", str(tmp_path / "cache"), "--out",
                                      str(tmp_path / "out"), "--eval-episodes", "0", *argv])
    with pytest.raises(SystemExit) as err:
        tutorial.main()
    return str(err.value)


def _mixed(tmp_path) -> list[str]:
    """An 8-dim-state and a 6-dim-state LeRobot dataset (two embodiments)."""
    e8, e6 = make_episode(6, 0, size=16), make_episode(6, 1, size=16)
    e6["state"] = e6["state"][:, :6]
    return [str(write_lerobot(tmp_path / "arm8", [(e8, "task a")])), str(write_lerobot(tmp_path / "arm6", [(e6, "task b")]))]


def test_an_image_size_the_encoder_cannot_take_is_refused_before_the_data_is_converted(tutorial, monkeypatch, tmp_path):
    sources = _mixed(tmp_path)
    msg = _main(tutorial, monkeypatch, tmp_path, "--dataset", *sources, "--gripper", "none", "--image-size", "60")
    assert "--image-size 60" in msg and "multiple of 16" in msg and "48 or 64" in msg, msg
    assert not (tmp_path / "cache" / "frames").exists()  # nothing converted
    assert not (tmp_path / "out").exists()


def test_mixed_state_sizes_get_an_error_naming_the_padding_flag_and_no_empty_out(tutorial, monkeypatch, tmp_path):
    msg = _main(tutorial, monkeypatch, tmp_path, "--dataset", *_mixed(tmp_path), "--gripper", "none",
                "--features", "physical-intelligence")
    assert "--pad-state-dim" in msg and "mixed embodiments" in msg, msg
    assert not (tmp_path / "out").exists()  # the failed first run removed the folder it made


def test_the_padding_flags_pad_like_the_python_api(tutorial, monkeypatch, tmp_path):
    monkeypatch.setattr(sys, "argv", ["train_libero.py", "--dataset", *_mixed(tmp_path), "--gripper", "none",
                                      "--features", "physical-intelligence", "--pad-state-dim", "8",
                                      "--cache", str(tmp_path / "cache")])
    args, overrides = tutorial.parse_args()
    cfg = tutorial.make_config(args, overrides)
    tutorial.check_args(args, cfg, 16)
    ds = tutorial.load_sources(args, cfg, args.dataset, ["none", "none"], 16)
    assert ds.data["observation", "state"].shape[-1] == 8
    valid = ds.data["state_dim_is_valid"]
    assert valid[ds.data["source"] == 0].all() and not valid[ds.data["source"] == 1][:, 6:].any()
    assert valid[ds.data["source"] == 1][:, :6].all()


def test_a_padding_size_other_than_the_models_is_refused_by_name(tutorial, monkeypatch, tmp_path):
    monkeypatch.setattr(sys, "argv", ["train_libero.py", "--dataset", "x", "--pad-state-dim", "9"])
    args, overrides = tutorial.parse_args()
    with pytest.raises(SystemExit, match=r"--pad-state-dim 9.*model\.state_dim=8.*model\.state_dim=9"):
        tutorial.check_args(args, tutorial.make_config(args, overrides), 16)


def test_a_suite_the_scripted_expert_cannot_demonstrate_lists_the_tasks_it_can(tutorial, monkeypatch, tmp_path):
    pytest.importorskip("libero")
    msg = _main(tutorial, monkeypatch, tmp_path, "--suite", "libero_goal")
    assert "only solves pick-and-place tasks" in msg and "task(s) [0] of libero_goal" in msg, msg
    assert "  8: put the bowl on the plate" in msg and "  7:" not in msg  # 7 turns on the stove
    assert not (tmp_path / "cache" / "demos").exists() and not (tmp_path / "out").exists()


def test_a_failed_demo_generation_leaves_no_empty_dataset_folder(tutorial, monkeypatch, tmp_path):
    from nowwam.demos import generate

    def failing(suite, tasks, demos, folder, **kwargs):
        (Path(folder) / "meta").mkdir(parents=True)  # what the writer makes before the first episode
        raise RuntimeError("simulated failure in the first episode")

    monkeypatch.setattr(generate, "generate_demos", failing)
    monkeypatch.setattr(sys, "argv", ["train_libero.py", "--cache", str(tmp_path / "cache"), "--demos", "2",
                                      "--eval-episodes", "2", "--image-size", "32"])
    args, overrides = tutorial.parse_args()
    tutorial.make_config(args, overrides)
    with pytest.raises(RuntimeError, match="simulated"):
        tutorial.scripted_dataset(args)
    demos = tmp_path / "cache" / "demos"
    assert demos.is_dir() and not [p for p in demos.iterdir() if not p.name.startswith(".")], list(demos.iterdir())


def test_a_failed_run_removes_only_a_folder_it_left_empty(tutorial, tmp_path):
    empty, used = tmp_path / "empty", tmp_path / "used"
    for folder in (empty, used):
        (folder / "logs").mkdir(parents=True)
        (folder / tutorial.LOCK_NAME).write_text("{}")
    (used / "logs" / "notes.txt").write_text("a file the run did not make")
    tutorial.remove_if_left_empty(empty)
    tutorial.remove_if_left_empty(used)
    assert not empty.exists() and (used / "logs" / "notes.txt").read_text() == "a file the run did not make"
