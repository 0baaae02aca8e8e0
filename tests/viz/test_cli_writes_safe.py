"""`python -m nowwam.viz` writes nothing outside the folder it writes in (issue "policies and runs as
users keep and share them", item 6): a planted ``training_curves.png`` link, an ``--out`` folder linked
elsewhere. No training: a run folder made by hand."""
import json
import os

from nowwam.viz.__main__ import main

PNG = b"\x89PNG\r\n\x1a\n"


def _run(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    victim = outside / "victim.txt"
    victim.write_text("precious\n")
    run = tmp_path / "run"
    run.mkdir()
    (run / "loss_curve.csv").write_text("step,loss,lr\n1,1.0,0.1\n2,0.5,0.1\n3,0.25,0.1\n")  # the trainer's sink
    recs = [{"key": f"k{i}", "suite": "libero_goal", "task": "t", "category": None, "seed": i, "success": i == 0,
             "steps": 3, "time_s": 0.0, "error": None} for i in range(2)]
    (run / "eval_records.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    return run, victim


def test_training_curves_never_write_through_a_planted_link(tmp_path, capsys):
    run, victim = _run(tmp_path)
    (run / "training_curves.png").symlink_to(victim)
    assert main(["training", str(run)]) == 2  # savefig followed the link and overwrote the victim
    assert "training_curves.png" in capsys.readouterr().err and victim.read_text() == "precious\n"
    (run / "training_curves.png").unlink()
    (run / "curves_elsewhere.png").write_bytes(b"old")
    (run / "training_curves.png").symlink_to(run / "curves_elsewhere.png")  # a link inside: replaced, not followed
    assert main(["training", str(run)]) == 0
    png = run / "training_curves.png"
    assert not png.is_symlink() and png.read_bytes().startswith(PNG)
    assert (run / "curves_elsewhere.png").read_bytes() == b"old"
    assert main(["training", str(run), "--out", str(run / "other.png")]) == 0
    assert (run / "other.png").read_bytes().startswith(PNG)


def test_plots_out_at_a_folder_linked_elsewhere_is_refused(tmp_path, capsys):
    run, victim = _run(tmp_path)
    (run / "plots").symlink_to(victim.parent, target_is_directory=True)
    before = sorted(os.listdir(victim.parent))
    assert main(["plots", "--records", str(run / "eval_records.jsonl"), "--out", str(run / "plots")]) == 2
    assert "--out folder" in capsys.readouterr().err
    assert sorted(os.listdir(victim.parent)) == before  # nothing written where the link points
    assert main(["training", str(run), "--out", str(run / "plots" / "curves.png")]) == 2
    assert sorted(os.listdir(victim.parent)) == before
    assert main(["plots", "--records", str(run / "eval_records.jsonl"), "--out", str(run / "real")]) == 0
    assert (run / "real" / "eval_success.png").is_file()


def test_attention_default_folder_planted_as_a_link_is_refused_before_anything_loads(tmp_path, capsys):
    run, victim = _run(tmp_path)  # no policy in it: the refusal must come first, by name
    (run / "attention_maps").symlink_to(victim.parent, target_is_directory=True)
    before = sorted(os.listdir(victim.parent))
    assert main(["attention", str(run)]) == 2
    assert "attention output folder" in capsys.readouterr().err
    assert sorted(os.listdir(victim.parent)) == before
