"""Issue 31 item 2: ``python -m nowwam.eval --policy <folder>`` takes protocol, precision, render size, instruction
mode and chunking from the folder's ``config.json`` ``eval`` section; an explicit different value is refused by
name (exit 2); a policy on envs built at another image size is refused by name, not resized silently."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from nowwam.data import BoundsNormalize
from nowwam.eval import ConstantChunkPolicy, EvalTask, evaluate, read_records
from nowwam.eval.__main__ import main
from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY
from nowwam.modules.model import NowWAM
from nowwam.policy_folder import EncoderSpec, NowWAMPolicy

sys.path.insert(0, str(Path(__file__).parent))
import fake_env  # noqa: E402

SPEC = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3))
EVAL = {"chunk_execute": 3, "protocol": "long", "precision": "bf16_fp32_residual", "render_size": 48,
        "liberoplus_task_string": "verbatim", "liberoplus_rollout": None}
BASE = ["--suites", "libero_goal", "--task-ids", "0", "--episodes", "1", "--env-fn", "fake_env:policy_env_fn",
        "--no-progress"]


def _folder(root: Path, eval_section: dict, chunk_size: int = 4) -> Path:
    torch.manual_seed(0)
    config = {"model": {"chunk_size": chunk_size}, "data": {"normalizer": "minmax", "render_reflections": False},
              "eval": eval_section}
    model = NowWAM.from_config(config["model"], text_dim=48)
    norm = BoundsNormalize({ACTION_CHUNK_KEY: (-torch.ones(7), 2 * torch.ones(7)), STATE_KEY: (torch.zeros(8), torch.ones(8))})
    path = root / "tiny"
    NowWAMPolicy.from_parts(model, config, SPEC, norm, gripper={"convention": "unit", "index": 6}).save_pretrained(path)
    return path


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return _folder(tmp_path_factory.mktemp("policy"), EVAL)


def test_the_folders_eval_section_is_the_default(tmp_path, folder):
    fake_env.POLICY_ENV_LOG.clear()
    results = tmp_path / "r.jsonl"
    assert main(["--results", str(results), "--policy", str(folder), *BASE]) == 0
    setup = read_records(results)[0]["setup"]
    assert setup["precision"] == "bf16_fp32_residual" and setup["execute"] == 3
    options = setup["env_options"]
    assert (options["max_steps"], options["settle_steps"], options["render_size"], options["image_size"]) == \
        ("long", 30, 48, 32)
    table = (tmp_path / "success_table.txt").read_text()
    assert table.splitlines()[0] == "Setup: protocol long | precision bf16_fp32_residual | instructions task"


@pytest.mark.parametrize("flags, message", [
    (["--protocol", "standard"], "--protocol standard: the policy in"),
    (["--precision", "fp32"], "eval.precision='bf16_fp32_residual'"),
    (["--render-size", "64"], "eval.render_size=48"),
    (["--execute", "2"], "eval.chunk_execute=3"),
])
def test_an_explicit_value_against_the_folders_eval_section_is_refused(tmp_path, folder, capsys, flags, message):
    with pytest.raises(SystemExit) as err:
        main(["--results", str(tmp_path / "r.jsonl"), "--policy", str(folder), *BASE, *flags])
    assert err.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "r.jsonl").exists()


def test_an_instruction_mode_against_the_folder_is_refused_on_liberoplus(tmp_path, folder, capsys):
    with pytest.raises(SystemExit) as err:
        main(["--results", str(tmp_path / "r.jsonl"), "--policy", str(folder), "--benchmark", "liberoplus",
              "--suites", "libero_goal", "--limit", "1", "--env-fn", "fake_env:policy_env_fn", "--no-progress",
              "--liberoplus-task-string", "stripped"])
    assert err.value.code == 2 and "eval.liberoplus_task_string='verbatim'" in capsys.readouterr().err


def test_a_folder_stating_execute_above_its_chunk_is_refused_not_clamped(tmp_path, capsys):
    bad = _folder(tmp_path, {"chunk_execute": 12}, chunk_size=8)
    with pytest.raises(SystemExit) as err:
        main(["--results", str(tmp_path / "r.jsonl"), "--policy", str(bad), *BASE])
    assert err.value.code == 2 and "--execute 12 must be in 1..--chunk-size 8" in capsys.readouterr().err


def test_a_policy_on_envs_of_another_image_size_is_refused_by_name(tmp_path, folder):
    policy = NowWAMPolicy.from_pretrained(folder)  # reads 32-px images
    tasks = [EvalTask("libero_goal", 0, name="t0", options={"max_episode_steps": 2})]
    with pytest.raises(ValueError, match="the policy reads 32-px images but the libero envs are built at 224 px"):
        evaluate(tasks, tmp_path / "r.jsonl", policy=policy, env_options={"image_size": 224}, chunk_size=4,
                 execute=3, env_fn=fake_env.policy_env_fn, progress=False)
    # a policy of no stated size (the harness's built-ins) is the caller's business
    evaluate(tasks, tmp_path / "ok.jsonl", policy=ConstantChunkPolicy(), env_options={"image_size": 224},
             env_fn=fake_env.policy_env_fn, progress=False)


def test_a_folder_that_states_no_execute_runs_the_papers_12_at_most_its_chunk(tmp_path):
    """A folder saved without ``eval.chunk_execute`` (older ones): 12 steps per chunk, never more than the chunk."""
    folder = _folder(tmp_path, {}, chunk_size=4)
    results = tmp_path / "r.jsonl"
    assert main(["--results", str(results), "--policy", str(folder), *BASE]) == 0
    assert read_records(results)[0]["setup"]["execute"] == 4
