"""Issue 24 item 4: ``python -m nowwam.eval --policy <folder>`` (or a hub id) evaluates a policy folder without a
factory module; the folder's recipe (image size, chunking, reflections) and gripper convention apply."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest
import torch

from nowwam.data import BoundsNormalize
from nowwam.eval import read_records
from nowwam.eval.__main__ import main
from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY
from nowwam.modules.model import NowWAM
from nowwam.policy_folder import EncoderSpec, NowWAMPolicy

sys.path.insert(0, str(Path(__file__).parent))
import fake_env  # noqa: E402

SPEC = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3))
CONFIG = {"model": {"chunk_size": 4}, "data": {"normalizer": "minmax", "render_reflections": False},
          "eval": {"chunk_execute": 3}}
COMMIT = "0123456789abcdef0123456789abcdef01234567"
BASE = ["--suites", "libero_goal", "--task-ids", "0", "--episodes", "2", "--env-fn", "fake_env:policy_env_fn",
        "--no-progress"]


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    torch.manual_seed(0)
    model = NowWAM.from_config(CONFIG["model"], text_dim=48)
    norm = BoundsNormalize({ACTION_CHUNK_KEY: (-torch.ones(7), 2 * torch.ones(7)), STATE_KEY: (torch.zeros(8), torch.ones(8))})
    path = tmp_path_factory.mktemp("policy") / "tiny"
    # "unit": the data's gripper is 0 / 1; the simulator must still get exactly -1 / +1
    NowWAMPolicy.from_parts(model, CONFIG, SPEC, norm, gripper={"convention": "unit", "index": 6}).save_pretrained(path)
    return path


def _ok(records, n=2):
    assert len(records) == n and all(r["error"] is None for r in records), [r["error"] for r in records]
    assert all(r["steps"] == 6 for r in records)


def test_policy_folder_runs_in_process_with_its_recipe_and_gripper_convention(tmp_path, folder):
    fake_env.POLICY_ENV_LOG.clear()
    results = tmp_path / "r.jsonl"
    assert main(["--results", str(results), "--policy", str(folder), *BASE]) == 0
    records = read_records(results)
    _ok(records)
    setup = records[0]["setup"]
    assert setup["chunk_size"] == 4 and setup["execute"] == 3  # from the folder, not the CLI's 16 / 12
    assert setup["policy"] == "policy-folder" and setup["policy_recipe"]["data.gripper"] == "unit"
    options, actions = fake_env.POLICY_ENV_LOG[0]
    assert options["image_size"] == 32  # the folder's image size
    assert options["render"].reflections is False  # trained on frames without reflections
    grip = torch.stack(actions)[..., 6]
    assert len(actions) == 6 and set(grip.unique().tolist()) <= {-1.0, 1.0}


def test_policy_folder_runs_in_a_spawned_worker_and_resumes_after_a_move(tmp_path, folder):
    results = tmp_path / "r.jsonl"
    assert main(["--results", str(results), "--policy", str(folder), *BASE, "--workers", "1"]) == 0
    _ok(read_records(results))
    moved = tmp_path / "elsewhere" / "tiny"
    shutil.copytree(folder, moved)
    # same weights and recipe from another path: a resume (nothing re-run), not a changed setup
    assert main(["--results", str(results), "--policy", str(moved), *BASE, "--episodes", "3"]) == 0
    _ok(read_records(results), 3)


@pytest.mark.parametrize("flags, message", [
    (["--image-size", "64"], "data.image_size=32 but 64 was requested"),
    (["--chunk-size", "16"], "model.chunk_size=4 but 16 was requested"),
])
def test_an_explicit_value_against_the_folder_recipe_is_refused(tmp_path, folder, capsys, flags, message):
    with pytest.raises(SystemExit) as err:
        main(["--results", str(tmp_path / "r.jsonl"), "--policy", str(folder), *BASE, *flags])
    assert err.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "r.jsonl").exists()


def test_a_hub_id_is_downloaded_once_and_evaluated(tmp_path, folder, monkeypatch):
    import huggingface_hub.constants as constants

    repo = tmp_path / "hub" / "models--nowwam-org--tiny-policy"
    shutil.copytree(folder, repo / "snapshots" / COMMIT)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(COMMIT)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    results = tmp_path / "r.jsonl"
    assert main(["--results", str(results), "--policy", "nowwam-org/tiny-policy", *BASE, "--episodes", "1"]) == 0
    _ok(read_records(results), 1)


def test_a_missing_folder_or_unknown_hub_id_is_a_clear_error(tmp_path, capsys, monkeypatch):
    import huggingface_hub.constants as constants

    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    with pytest.raises(SystemExit) as err:
        main(["--results", str(tmp_path / "r.jsonl"), "--policy", "nowwam-org/absent", *BASE])
    assert err.value.code == 2 and "nowwam-org/absent" in capsys.readouterr().err
    not_a_policy = tmp_path / "empty"
    not_a_policy.mkdir()
    with pytest.raises(SystemExit) as err:
        main(["--results", str(tmp_path / "r.jsonl"), "--policy", str(not_a_policy), *BASE])
    assert err.value.code == 2 and "config.json not found" in capsys.readouterr().err


def test_precision_reaches_the_folders_actor_and_the_records(tmp_path, folder):
    from nowwam.eval.policies import policy_folder_factory

    factory, _, _ = policy_folder_factory(folder, precision="bf16_fp32_residual")
    policy = factory()
    actor = next(m for m in policy.modules() if type(m).__name__ == "NowWAMActor")
    assert actor.precision == "bf16_fp32_residual"
    results = tmp_path / "r.jsonl"
    assert main(["--results", str(results), "--policy", str(folder), "--precision", "bf16", *BASE]) == 0
    records = read_records(results)
    _ok(records)
    assert records[0]["setup"]["precision"] == "bf16"
    with pytest.raises(SystemExit):
        main(["--results", str(tmp_path / "x.jsonl"), "--policy", str(folder), "--precision", "fp16", *BASE])


def test_a_folder_without_gripper_convention_is_refused_before_any_worker_starts(tmp_path, capsys):
    torch.manual_seed(0)
    model = NowWAM.from_config(CONFIG["model"], text_dim=48)
    norm = BoundsNormalize({ACTION_CHUNK_KEY: (-torch.ones(7), 2 * torch.ones(7)), STATE_KEY: (torch.zeros(8), torch.ones(8))})
    path = tmp_path / "no_gripper"
    NowWAMPolicy.from_parts(model, CONFIG, SPEC, norm, gripper=None).save_pretrained(path)
    with pytest.raises(SystemExit):
        main(["--results", str(tmp_path / "r.jsonl"), "--policy", str(path), "--workers", "1", *BASE])
    assert "records no gripper convention" in capsys.readouterr().err
    assert not (tmp_path / "r.jsonl").exists()


def test_a_config_linked_out_of_the_folder_is_refused_before_it_is_read(folder, tmp_path, capsys):
    """The harness's loader takes the policy folder's one link rule (nowwam.hub_cache) before reading config.json."""
    from nowwam.eval.policies import policy_folder_factory
    from nowwam.safe_write import UnsafePathError

    planted = tmp_path / "p"
    shutil.copytree(folder, planted)
    elsewhere = tmp_path / "elsewhere.json"
    elsewhere.write_text((planted / "config.json").read_text())  # a readable, valid file: only the rule stops it
    (planted / "config.json").unlink()
    (planted / "config.json").symlink_to(elsewhere)
    with pytest.raises(UnsafePathError, match="config.json resolves outside"):
        policy_folder_factory(planted)
    with pytest.raises(SystemExit) as stop:
        main(["--policy", str(planted), "--results", str(tmp_path / "r.jsonl"), *BASE])
    assert stop.value.code == 2 and "config.json resolves outside" in capsys.readouterr().err
    assert not (tmp_path / "r.jsonl").exists()
