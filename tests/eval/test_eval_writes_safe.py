"""Issue 21 item 2: a results folder someone sent you cannot redirect the harness's writes.

Each test plants a symlink where the harness writes (the records log, a table, a shard
manifest's or the merge's old fixed temp name, a video) pointing at a file outside the
folder, and checks that the file outside is never written.
"""
import hashlib
import re
import sys
from pathlib import Path

import pytest

from nowwam.eval import ConstantChunkPolicy, EvalTask, evaluate, libero_tasks, merge_shards, save_table
from nowwam.eval.__main__ import main
from nowwam.eval.shard import shard_manifest_path
from nowwam.safe_write import UnsafePathError

HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))
from fake_env import cli_env_fn, fake_env_fn  # noqa: E402

ROOT = HERE.parents[1]
KW = dict(policy=ConstantChunkPolicy(), env_fn=cli_env_fn, env_options={"max_steps": 12}, progress=False)


def _victim(tmp_path):
    victim = tmp_path / "outside" / "victim.txt"
    victim.parent.mkdir()
    victim.write_text("precious\n")
    return victim


def _tasks():
    return libero_tasks(["libero_goal"], task_ids=[0, 1], episodes=2)


def _rec(key):
    return {"key": key, "suite": "libero_goal", "task": "t", "category": None, "seed": 0, "success": True,
            "steps": 1, "time_s": 0.0, "error": None}


def test_records_log_that_is_a_symlink_is_refused(tmp_path):
    victim = _victim(tmp_path)
    results = tmp_path / "sent" / "r.jsonl"
    results.parent.mkdir()
    results.symlink_to(victim)
    with pytest.raises(UnsafePathError, match="symlink"):
        evaluate(_tasks(), results, **KW)
    assert victim.read_text() == "precious\n"


def test_tables_never_write_through_a_planted_link(tmp_path):
    victim = _victim(tmp_path)
    out = tmp_path / "sent"
    out.mkdir()
    (out / "success_table.md").symlink_to(victim)
    with pytest.raises(UnsafePathError, match="success_table.md"):
        save_table([_rec("a")], out)
    assert victim.read_text() == "precious\n"
    (out / "success_table.md").unlink()
    paths = save_table([_rec("a")], out)
    assert paths["md"].read_text().startswith("| Suite")


def test_shard_manifest_and_merge_use_no_fixed_temp_name(tmp_path):
    victim = _victim(tmp_path)
    results = tmp_path / "sent" / "r.jsonl"
    results.parent.mkdir()
    # the names the old writers used for their temporary files
    manifest = shard_manifest_path(results, 1, 2)
    manifest.with_name(manifest.name + ".tmp").symlink_to(victim)
    results.with_name(results.name + ".tmp").symlink_to(victim)
    for k in (1, 2):
        evaluate(_tasks(), results, shard=(k, 2), **KW)
    assert len(merge_shards(results)) == 4
    assert victim.read_text() == "precious\n"
    # a merged results file planted as a link out of the folder is refused, not written through
    results.unlink()
    results.symlink_to(victim)
    with pytest.raises(UnsafePathError):
        merge_shards(results, overwrite=True)
    assert victim.read_text() == "precious\n"


def test_a_video_planted_as_a_link_is_not_written_through(tmp_path):
    victim = _victim(tmp_path)
    task = EvalTask("libero_goal", 0, name="t0", seed=0, options={"succeed_at": 2, "image_size": 8})
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", task.key)[:180] + "_" + hashlib.sha1(task.key.encode()).hexdigest()[:8]
    videos = tmp_path / "videos"
    videos.mkdir()
    for suffix in (".mp4", ".gif"):
        (videos / f"{name}{suffix}").symlink_to(victim)
    with pytest.warns(RuntimeWarning, match="video not written"):
        records = evaluate([task], tmp_path / "r.jsonl", policy=ConstantChunkPolicy(), env_fn=fake_env_fn,
                           video_dir=videos, progress=False)
    assert records[0]["success"] and "symlink" in records[0]["video_error"]
    assert victim.read_text() == "precious\n"


def test_cli_refuses_a_linked_results_file_by_name(tmp_path, capsys):
    victim = _victim(tmp_path)
    results = tmp_path / "r.jsonl"
    results.symlink_to(victim)
    code = main(["--results", str(results), "--suites", "libero_goal", "--task-ids", "0", "--episodes", "1",
                 "--env-fn", "fake_env:cli_env_fn", "--max-steps", "12", "--no-progress"])
    assert code == 2
    assert "r.jsonl" in capsys.readouterr().err and victim.read_text() == "precious\n"


# savefig to anything but an in-memory buffer follows a link at the file's name
_PLAIN_WRITE = re.compile(r"\.write_text\(|\.write_bytes\(|(?<![\w.])open\([^)]*['\"][wa]b?['\"]|"
                          r"\.savefig\((?!\s*buffer\b)|imageio\.mimsave")


@pytest.mark.parametrize("root", ["nowwam/eval", "nowwam/viz", "tutorials/eval_libero_plus.py", "nowwam/data/video.py"])
def test_no_plain_writes_left(root):
    # every writer of these files goes through nowwam.safe_write: every file is scanned, none exempt
    # (train_plots.py was, and `viz training` overwrote a file through a planted training_curves.png)
    base = ROOT / root
    files = [base] if base.is_file() else sorted(base.rglob("*.py"))
    offenders = []
    for file in files:
        for number, line in enumerate(file.read_text().splitlines(), 1):
            if _PLAIN_WRITE.search(line) and ">>>" not in line:
                offenders.append(f"{file.relative_to(ROOT)}:{number}: {line.strip()}")
    assert not offenders, "\n".join(offenders)
