"""SMOKE TEST: a hold-pose + jitter dataset recorded through the RoboCasa bridge trains a tiny NowWAM a few
steps, and that policy runs through the bridge in the evaluation harness. Not a demonstration set."""
import json

import pytest
import torch

from nowwam.demos.robocasa_smoke import SMOKE_NOTE, record_smoke_dataset, smoke_training_batch, train_smoke_policy
from nowwam.envs.robocasa import make_robocasa_env
from nowwam.eval import evaluate, robocasa_tasks

pytestmark = pytest.mark.slow
SIZE = 32


def test_smoke_dataset_training_and_bridge_rollout(robocasa_python, tmp_path):
    env = make_robocasa_env("PnPMilkToMicrowaveClose", python=robocasa_python, image_size=SIZE, render_size=64,
                            crop_size=None, max_steps=50)
    try:
        root = record_smoke_dataset(env, tmp_path / "smoke", episodes=2, steps=10, seed=0)
    finally:
        env.close()
    assert (root / "SMOKE_TEST_DATASET.txt").read_text().strip() == SMOKE_NOTE
    assert json.loads((root / "meta" / "info.json").read_text())["total_frames"] == 20
    batch = smoke_training_batch(root)
    assert batch["vla_action", "chunk"].shape == (20, 16, 29) and batch["action_is_pad"][9, -1]
    # the jitter moved the joints a little: actions are near, not equal to, the state
    assert 0 < (batch["vla_action", "chunk"][:, 0] - batch["observation", "state"]).abs().mean() < 0.1

    policy, model, losses = train_smoke_policy(batch, steps=3, image_size=SIZE)
    assert len(losses) == 3 and all(torch.isfinite(torch.tensor(losses)))

    tasks = robocasa_tasks(["PnPMilkToMicrowaveClose"], episodes=1)
    records = evaluate(tasks, tmp_path / "r.jsonl", policy=policy, chunk_size=16, execute=16, progress=False,
                       env_options={"max_steps": 6, "image_size": SIZE, "render_size": 64, "crop_size": None,
                                    "python": robocasa_python})
    assert records[0]["error"] is None and records[0]["steps"] == 6, records[0]
