"""benchmarks/ablation_pocket.py: what each cell runs, resumability by summary, and the pooled table."""
import json

import pytest

from bench_tables import table_rows  # noqa: F401  (first: puts benchmarks/ on sys.path)
import ablation_pocket as study  # noqa: E402

from nowwam.envs.perturbations import build_perturbations  # noqa: E402
from nowwam.training import apply_overrides  # noqa: E402
from nowwam.training.config import ExperimentConfig  # noqa: E402


def test_every_cell_is_a_valid_config_of_the_tutorial():
    assert len(study.cells()) == 12
    from nowwam.modules import NowWAM
    from nowwam.training import build_loss

    model = NowWAM.tiny(chunk_size=4)
    for objective, overrides in study.OBJECTIVES.items():
        cfg = apply_overrides(ExperimentConfig(), list(overrides))  # a typo in an override fails here
        build_loss(model, cfg.loss, apply_noiser=False)  # as train_libero.py builds it (the trainer noises the batch)
        if objective == "future16":
            assert (cfg.loss.visual_target, cfg.loss.target_offset) == ("future", 16)
            assert cfg.data.augment == "none"  # its target table is read from un-augmented latents
        if objective == "clean":
            assert cfg.loss.sigma_sampling == "clean"
        if objective == "lowvis":
            assert cfg.loss.lambda_vis == 0.05 and cfg.loss.visual_target == "current"


def test_perturbation_specs_build():
    for category, spec in study.PERTURBATIONS.items():
        hooks, pixel, other = build_perturbations([spec], seed=1)
        assert len(hooks) + len(pixel) + len(other) == 1, category


def test_dry_run_lists_the_commands_and_skips_finished_runs(tmp_path, capsys):
    done = tmp_path / "random-current" / "seed0"
    done.mkdir(parents=True)
    (done / "eval_summary.json").write_text(json.dumps({"episodes": 20, "successes": 9}))
    study.main(["--dry-run", "--out", str(tmp_path), "--cells", "random-current", "pocket-future16", "--seeds", "0",
                "--perturb", "camera"])
    out = capsys.readouterr().out
    assert "random-current seed 0: done, skipped" in out
    line = next(x for x in out.splitlines() if "pocket-future16/seed0" in x and "train_libero.py" in x)
    assert "loss.visual_target=future loss.target_offset=16" in line and "--no-pocket" not in line
    assert "--eval-episodes 20" in line and "--tasks 0" in line


def test_table_pools_seeds_with_wilson_intervals(tmp_path):
    for seed, (k, n) in enumerate([(12, 20), (16, 20)]):
        run = tmp_path / "pocket-current" / f"seed{seed}"
        (run / "perturb_camera").mkdir(parents=True)
        (run / "eval_summary.json").write_text(json.dumps({"episodes": n, "successes": k}))
        (run / "perturb_camera" / "summary.json").write_text(json.dumps({"episodes": 20, "successes": 5}))
    md = tmp_path / "t.md"
    study.main(["--table", "--out", str(tmp_path), "--markdown", str(md)])
    row = table_rows(md.read_text(), "| cell")[0]
    assert row[0] == "pocket-current" and row[1] == "2 (12/20, 16/20)"
    lo, hi = study.wilson(28, 40)
    assert row[2] == f"70% (28/40) [{100 * lo:.0f}, {100 * hi:.0f}]"
    assert study.table(type("A", (), {"out": str(tmp_path / "none")})()).count("\n") == 0  # header only
    assert row[3].startswith("25% (10/40)") and row[4] == "-" and row[-1] == "84.97"


@pytest.mark.parametrize("argv, message", [(["--tasks", "0", "--episodes", "10"], "fewer than 20"),
                                           (["--bogus"], "unknown arguments")])
def test_bad_arguments_are_refused(tmp_path, argv, message, capsys):
    with pytest.raises(SystemExit):
        study.main(["--dry-run", "--out", str(tmp_path), *argv])
    assert message in capsys.readouterr().err


def test_demos_and_overrides_reach_the_tutorial(tmp_path, capsys):
    study.main(["--dry-run", "--out", str(tmp_path), "--demos", "24", "optim.schedule=cosine",
                "--cells", "pocket-current", "--seeds", "3"])
    line = next(x for x in capsys.readouterr().out.splitlines() if "train_libero.py" in x)
    assert "--demos 24" in line and "train.seed=3" in line and line.endswith("optim.schedule=cosine")


def test_a_folder_of_runs_made_with_other_settings_is_refused(tmp_path, capsys):
    (tmp_path / "study.json").write_text(json.dumps({"suite": "libero_object", "tasks": [0], "episodes": 20,
                                                     "demos": None, "overrides": []}))
    study.main(["--dry-run", "--out", str(tmp_path), "--cells", "pocket-current", "--seeds", "0"])  # same: accepted
    with pytest.raises(SystemExit, match=r"other settings \(demos: None there, 24 now"):
        study.main(["--dry-run", "--out", str(tmp_path), "--demos", "24", "--cells", "pocket-current"])
    for bad in ("{not json", "[1, 2]"):
        (tmp_path / "study.json").write_text(bad)
        with pytest.raises(SystemExit, match="unreadable"):
            study.main(["--dry-run", "--out", str(tmp_path), "--cells", "pocket-current"])


def test_the_first_real_call_records_its_settings(tmp_path):
    args = type("A", (), {"suite": "libero_object", "tasks": [1], "episodes": 20, "demos": 24, "out": str(tmp_path),
                          "dry_run": False})()
    study.check_study_settings(args, ["loss.lambda_vis=0.05"])
    assert json.loads((tmp_path / "study.json").read_text()) == {
        "suite": "libero_object", "tasks": [1], "episodes": 20, "demos": 24, "overrides": ["loss.lambda_vis=0.05"]}
    study.check_study_settings(args, ["loss.lambda_vis=0.05"])  # the same settings again: fine
