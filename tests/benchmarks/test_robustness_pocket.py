"""benchmarks/robustness_pocket.py: the plan, the held-out init states, the LIBERO-Plus sample, the tables, bad flags."""
import argparse
import json
from types import SimpleNamespace

import pytest

from bench_tables import table_rows  # noqa: F401  (first: puts benchmarks/ on sys.path)
import robustness_pocket as study  # noqa: E402


@pytest.fixture
def no_assets_check(monkeypatch):
    """The sample draw asks which tasks lack assets; here: task names ending in _1 do (no simulator import)."""
    import nowwam.envs.liberoplus as lp

    monkeypatch.setattr(lp, "runnable_tasks", lambda tasks, assets: (
        [t for t in tasks if not t.name.endswith("_1")], {t.name: ["x"] for t in tasks if t.name.endswith("_1")}))


def test_dry_run_plans_cells_by_seeds_with_held_out_init_states(tmp_path, capsys, no_assets_check):
    assert study.main(["--dry-run", "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    train = [x for x in lines if "train_libero.py" in x]
    assert len(train) == 6  # 3 cells x seeds 0 1
    assert sum("--random-backbone" in x for x in train) == 2 and sum("loss.visual_loss=false" in x for x in train) == 2
    assert not any("--no-pocket" in x for x in train)  # scratch-current is not a default cell
    assert all("--tasks 0 1 2 3 4 5 6 7 8 9" in x and "--eval-episodes 0" in x and "train.resume=true" in x
               for x in train)
    clean = [x for x in lines if "-m nowwam.eval" in x]
    assert len(clean) == 6 and all("--init-states " + " ".join(map(str, range(20))) in x for x in clean)
    demos = study.demo_attempt_states(12)
    assert demos[0] == 49 and not set(demos) & set(range(20))
    assert not (tmp_path / "study.json").exists() and not (tmp_path / "liberoplus_sample.json").exists()
    # clean scores of every run come before any LIBERO-Plus evaluation (a partial study compares the cells)
    first_plus = next(i for i, x in enumerate(lines) if "LIBERO-Plus, 280 tasks" in x)
    assert max(i for i, x in enumerate(lines) if "-m nowwam.eval" in x) < first_plus


def test_the_study_trains_at_its_scale_and_an_override_after_it_wins(tmp_path, capsys, no_assets_check):
    study.main(["--dry-run", "--out", str(tmp_path), "--cells", "pocket-current", "--seeds", "0"])
    (train,) = [x for x in capsys.readouterr().out.splitlines() if "train_libero.py" in x]
    assert all(o in train for o in study.STUDY_TRAIN)
    study.main(["train.steps=7", "--dry-run", "--out", str(tmp_path), "--cells", "pocket-current", "--seeds", "0"])
    (train,) = [x for x in capsys.readouterr().out.splitlines() if "train_libero.py" in x]
    assert train.index("train.steps=7") > train.index("train.steps=10000")  # applied later, so it wins
    study.main(["--dry-run", "--quick", "--out", str(tmp_path / "q")])
    assert all("train.steps=20" in x and "train.steps=10000" not in x
               for x in capsys.readouterr().out.splitlines() if "train_libero.py" in x)


def test_held_out_check_refuses_a_demo_on_an_eval_state():
    study.check_held_out({"libero_object/0": [49, 30]}, list(range(20)))
    with pytest.raises(SystemExit, match="libero_object/3.*19"):
        study.check_held_out({"libero_object/3": [49, 19]}, list(range(20)))


def test_sample_is_drawn_once_and_stable_with_its_seed(tmp_path, no_assets_check):
    args = SimpleNamespace(out=str(tmp_path / "a"), sample_seed=0, per_category=40, dry_run=False)
    first = study.draw_sample(args)
    assert len(first) == 280 and {t["category"] for t in first} == set(study.CATEGORIES)
    assert all(sum(t["category"] == c for t in first) == 40 for c in study.CATEGORIES)
    assert all(t["suite"] == "libero_object" for t in first)
    assert {t["stand_in_assets"] for t in first} == {t["name"].endswith("_1") for t in first}
    again = study.draw_sample(SimpleNamespace(**{**vars(args), "out": str(tmp_path / "b")}))
    assert again == first  # the same seed draws the same tasks
    other = study.draw_sample(SimpleNamespace(**{**vars(args), "out": str(tmp_path / "c"), "sample_seed": 1}))
    assert other != first
    path = tmp_path / "a" / "liberoplus_sample.json"
    doc = json.loads(path.read_text())
    doc["tasks"] = doc["tasks"][:1]  # a read-back file is what is used: not redrawn
    path.write_text(json.dumps(doc))
    assert study.draw_sample(args) == doc["tasks"]
    with pytest.raises(SystemExit, match="drawn with"):
        study.draw_sample(SimpleNamespace(**{**vars(args), "sample_seed": 5}))


def _write(path, records):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def _rec(key, success, **kw):
    return {"key": key, "suite": "libero_object", "task": "t", "category": None, "seed": 0, "success": success,
            "steps": 1, "time_s": 0.1, "error": None, **kw}


def test_tables_from_records_wilson_partial_and_bar(tmp_path):
    settings = {"cells": ["pocket-current", "random-current"], "seeds": [0], "tasks": [0, 1], "demos": 1,
                "init_states": list(range(10)), "per_category": 2, "sample_seed": 0, "overrides": [], "quick": False}
    (tmp_path / "study.json").write_text(json.dumps(settings))
    # pocket-current: task 0 9/10, task 1 6/10 -> 15/20 pooled, every task >= 40 %: pass
    recs = [_rec(f"0/{i}", i < 9, task_id=0, episode=i) for i in range(10)]
    recs += [_rec(f"1/{i}", i < 6, task_id=1, episode=i) for i in range(10)]
    _write(tmp_path / "pocket-current" / "seed0" / "clean" / "eval_records.jsonl", recs)
    # random-current: only 3 episodes, one errored (not counted as done)
    _write(tmp_path / "random-current" / "seed0" / "clean" / "eval_records.jsonl",
           [_rec("0/0", True, task_id=0, episode=0), _rec("0/1", False, task_id=0, episode=1),
            {**_rec("0/2", False, task_id=0, episode=2), "error": "boom"}])
    plus = [_rec(f"p{c}{i}", i == 0, category=c, benchmark="liberoplus") for c in study.CATEGORIES for i in range(2)]
    _write(tmp_path / "pocket-current" / "seed0" / "liberoplus" / "eval_records.jsonl", plus)
    md, png = tmp_path / "t.md", tmp_path / "bars.png"
    assert study.main(["--table", "--out", str(tmp_path), "--markdown", str(md), "--plot", str(png)]) == 0
    text = md.read_text()
    assert "PARTIAL: 22 of 40 episodes recorded" in text  # clean: 20 + 2 of 2 runs x 2 tasks x 10
    assert "PARTIAL: 14 of 28 episodes recorded" in text  # LIBERO-Plus: 14 of 2 cells x 7 x 2
    rows = table_rows(text, "| cell | seed")
    lo, hi = study.wilson(15, 20)
    assert rows[0][:5] == ["pocket-current", "0", study.fmt(9, 10), study.fmt(6, 10),
                           f"75% (15/20) [{100 * lo:.0f}, {100 * hi:.0f}]"]
    assert rows[0][5] == "pass" and rows[1][5] == "-" and rows[1][2] == "50% (1/2) [9, 91]"
    plus_rows = table_rows(text, "| cell | camera")
    assert plus_rows[0][1] == study.fmt(1, 2) and plus_rows[0][8] == study.fmt(7, 14) and plus_rows[0][9] == "84.97"
    assert plus_rows[1][1] == "-" and plus_rows[1][9] == "58.14"
    assert "87.7 overall" in text and png.stat().st_size > 0


def test_clean_bar_fails_on_one_weak_task(tmp_path):
    settings = {"cells": ["pocket-current"], "seeds": [1], "tasks": [0, 1], "init_states": list(range(10)),
                "per_category": 1, "sample_seed": 0, "quick": True}
    recs = [_rec(f"0/{i}", True, task_id=0, episode=i) for i in range(10)]
    recs += [_rec(f"1/{i}", i < 3, task_id=1, episode=i) for i in range(10)]  # 13/20 pooled, task 1 30 %
    _write(tmp_path / "pocket-current" / "seed1" / "clean" / "eval_records.jsonl", recs)
    text = study.clean_table(settings, tmp_path, markdown=True)
    assert table_rows(text, "| cell | seed")[0][-1] == "FAIL"
    assert "QUICK SMOKE RUN" in text and "complete" in text and "PARTIAL" not in text


@pytest.mark.parametrize("argv, message", [
    (["--bogus"], "unknown arguments"),
    (["--demos", "14"], "init states [19]"),
    (["--tasks", "10"], "tasks 0-9"),
    (["--per-category", "10"], ">= 40 tasks per category"),
    (["--init-states", "0-60"], "not within 0-49"),
    (["--markdown", "t.txt"], "expected a .md file"),
    (["--cells", "pocket-uniform"], "invalid choice"),
])
def test_bad_flags_exit_2(tmp_path, argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        study.main(["--dry-run", "--out", str(tmp_path), *argv])
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_out_is_required(capsys):
    with pytest.raises(SystemExit) as exc:
        study.main(["--dry-run"])
    assert exc.value.code == 2 and "--out" in capsys.readouterr().err


def test_init_state_list():
    assert study.init_state_list("0-19") == list(range(20)) and study.init_state_list("3") == [3]
    with pytest.raises(argparse.ArgumentTypeError):
        study.init_state_list("5-2")


def test_a_snapshot_resumes_in_the_same_layout_and_a_failed_one_keeps_the_last(tmp_path):
    out = tmp_path / "out"
    settings = {"cells": ["pocket-current"], "seeds": [0], "tasks": [0], "demos": 1, "init_states": [0, 1],
                "per_category": 1, "sample_seed": 0, "overrides": [], "quick": False}
    (out).mkdir()
    (out / "study.json").write_text(json.dumps(settings))
    (out / "liberoplus_sample.json").write_text("{}")
    run = out / "pocket-current" / "seed0"
    _write(run / "clean" / "eval_records.jsonl", [_rec("0/0", True, task_id=0, episode=0)])
    for name, text in (("train_done.json", "{}"), ("train/run_info.json", "{}"), ("train/policy/model.safetensors", "w"),
                       ("train/policy/config.json", "{}"), ("train/checkpoints/step_1.pt", "big")):
        (run / name).parent.mkdir(parents=True, exist_ok=True)
        (run / name).write_text(text)
    _write(out / "random-current" / "seed0" / "clean" / "eval_records.jsonl", [])  # not trained: not copied
    snap = tmp_path / "snap"
    assert study.main(["--table", "--out", str(out), "--snapshot", str(snap)]) == 0
    files = {str(p.relative_to(snap)) for p in snap.rglob("*") if p.is_file()}
    assert files == {"study.json", "liberoplus_sample.json", "pocket-current/seed0/train_done.json",
                     "pocket-current/seed0/train/policy/model.safetensors",
                     "pocket-current/seed0/train/policy/config.json", "pocket-current/seed0/clean/eval_records.jsonl"}
    # the snapshot is an --out: its tables read the same records
    assert study.clean_table(settings, snap) == study.clean_table(settings, out)
    # a run holding a planted link: refused by name, the last snapshot kept whole, no staging folder left
    (run / "liberoplus").mkdir()
    (run / "liberoplus" / "eval_records.jsonl").symlink_to("/etc/passwd")
    with pytest.raises(SystemExit, match="is a link"):
        study.snapshot(out, snap)
    assert {str(p.relative_to(snap)) for p in snap.rglob("*") if p.is_file()} == files
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "snap"]


def test_a_snapshot_leaves_out_the_shipped_frozen_parts_and_a_resume_restores_them(tmp_path):
    """The policy's VAE / text encoder / tokenizer, byte for byte what the shipped stack stores: listed, not copied."""
    import torch

    from nowwam.data import BoundsNormalize
    from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY
    from nowwam.modules.model import NowWAM
    from nowwam.pocket.shipped import SHIPPED_DIR
    from nowwam.policy_folder import EncoderSpec, NowWAMPolicy

    out = tmp_path / "out"
    run = out / "random-current" / "seed0"
    (run / "train").mkdir(parents=True)
    (out / "study.json").write_text("{}")
    (run / "train_done.json").write_text("{}")
    spec = EncoderSpec(image_size=64, vae=str(SHIPPED_DIR), text_encoder=str(SHIPPED_DIR), text_hidden_layers=(1, 2, 3),
                       text_max_length=48)
    torch.manual_seed(0)
    model = NowWAM.from_config({"chunk_size": 4}, text_dim=16)
    norm = BoundsNormalize({ACTION_CHUNK_KEY: (-torch.ones(7), torch.ones(7)), STATE_KEY: (torch.zeros(8), torch.ones(8))})
    NowWAMPolicy.from_parts(model, {"model": {"chunk_size": 4}}, spec, norm,
                            gripper={"convention": "pm1", "index": 6}).save_pretrained(run / "train" / "policy")
    before = study._frozen_part_files(run / "train" / "policy")
    assert {k.split("/")[0] for k in before} == {"vae", "text_encoder", "tokenizer"}

    snap = tmp_path / "snap"
    study.snapshot(out, snap)
    kept = snap / "random-current" / "seed0"
    assert not (kept / "train" / "policy" / "vae").exists() and (kept / "train" / "policy" / "model.safetensors").exists()
    assert json.loads((kept / study.FROZEN_MARKER).read_text())["files"] == before
    study.restore_frozen_parts(kept)  # as the next sitting does before it evaluates
    assert study._frozen_part_files(kept / "train" / "policy") == before
    NowWAMPolicy.from_pretrained(kept / "train" / "policy")  # a whole policy folder again
    # a tampered part is not silently replaced by the shipped one: the run is named and retraining offered
    (kept / "train" / "policy" / "vae" / "config.json").write_text("{}")
    marker = json.loads((kept / study.FROZEN_MARKER).read_text())
    marker["files"]["vae/config.json"] = "0" * 64
    (kept / study.FROZEN_MARKER).write_text(json.dumps(marker))
    with pytest.raises(SystemExit, match="remove .*train_done.json"):
        study.restore_frozen_parts(kept)


def test_the_committed_snapshot_resumes(tmp_path):
    """benchmarks/results/robustness: its tables read, and each policy's frozen parts restore from the shipped stack."""
    import shutil
    from pathlib import Path

    from nowwam.policy_folder import NowWAMPolicy

    committed = Path(study.ROOT) / "benchmarks" / "results" / "robustness"
    settings = json.loads((committed / "study.json").read_text())
    assert "PARTIAL" in study.clean_table(settings, committed) or "complete" in study.clean_table(settings, committed)
    out = tmp_path / "out"
    shutil.copytree(committed, out)
    runs = sorted(p.parent for p in out.glob("*/seed*/train_done.json"))
    assert runs
    for run in runs:
        study.restore_frozen_parts(run)
        NowWAMPolicy.from_pretrained(run / "train" / "policy")
