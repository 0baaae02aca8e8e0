"""A RoboCasa GR1 SMOKE dataset and a few-step training run through the bridge.

THIS IS A SMOKE TEST, NOT A DEMONSTRATION SET. No RoboCasa demonstrations are
available offline, so the "expert" here holds the robot's pose and adds small
random joint motions; nothing in it solves a task. It exists to prove that the
whole path works end to end -- simulator in its own interpreter, TorchRL env,
LeRobot dataset on disk, normalisation, a NowWAM flow-head model trained a few
steps, and that policy driven through the bridge by the evaluation harness.

**Tutorial infrastructure, not part of the library API.** Its few-step
training loop (:func:`train_smoke_policy`) is a third, minimal loop kept for
this smoke path only; real training goes through
:class:`nowwam.training.Trainer`. The library never imports this module.

    record_smoke_dataset(env, root)       # episodes of hold-pose + jitter, LeRobot layout
    batch = smoke_training_batch(root)    # frames + 16-step action chunks
    policy, model, losses = train_smoke_policy(batch, steps=3)
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from nowwam.keys import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, ACTION_KEY, INSTRUCTION_KEY, STATE_KEY

__all__ = ["SMOKE_NOTE", "JointJitterPolicy", "record_smoke_dataset", "smoke_training_batch", "train_smoke_policy"]

SMOKE_NOTE = ("SMOKE TEST dataset: hold-pose + small random joint motions recorded through the RoboCasa bridge; "
              "not demonstrations, solves nothing; for end-to-end plumbing checks only.")


class JointJitterPolicy(TensorDictModuleBase):
    """Hold the current joint pose plus a small Gaussian jitter, clipped to the action bounds.

    Args:
        low / high: the env's action bounds ``[29]``.
        motion: standard deviation of the jitter (radians; hands in their [-1, 1] units).
        generator: random source (seed it for a reproducible dataset).
    """

    def __init__(self, low: torch.Tensor, high: torch.Tensor, motion: float = 0.02, generator: torch.Generator | None = None):
        super().__init__()
        if not motion >= 0:
            raise ValueError(f"motion must be >= 0, got {motion}")
        self.low, self.high, self.motion, self.generator = low.float(), high.float(), float(motion), generator
        self.in_keys, self.out_keys = [STATE_KEY], [ACTION_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(STATE_KEY)
        noise = torch.randn(state.shape, generator=self.generator) * self.motion
        tensordict.set(ACTION_KEY, torch.maximum(torch.minimum(state + noise, self.high), self.low))
        return tensordict


def record_smoke_dataset(env, root: str | os.PathLike, *, episodes: int = 2, steps: int = 24, motion: float = 0.02,
                         seed: int = 0) -> Path:
    """Record ``episodes`` x ``steps`` frames of :class:`JointJitterPolicy` into a LeRobot dataset at ``root``.

    Features: ``image`` (ego view), ``state`` (29), ``actions`` (29); the task
    string is the episode's instruction. ``root/SMOKE_TEST_DATASET.txt`` says
    what the data is (see :data:`SMOKE_NOTE`).

    Args:
        env: a RoboCasa env (:func:`~nowwam.envs.robocasa.make_robocasa_env`), not batched.
        root: the dataset folder (must not hold a dataset).
        episodes / steps: how much to record (episode ``k`` resets with seed ``seed + k``).
        motion: jitter scale.
        seed: base seed of the episodes and the jitter.
    """
    from nowwam.data.lerobot_writer import LeRobotWriter

    if episodes < 1 or steps < 1:
        raise ValueError(f"episodes and steps must be >= 1, got {episodes} / {steps}")
    root = Path(root)
    policy = JointJitterPolicy(env.action_spec.space.low, env.action_spec.space.high, motion,
                               torch.Generator().manual_seed(seed))
    with LeRobotWriter(root, fps=20, camera_features=["image"], robot_type="GR1ArmsAndWaistFourierHands") as writer:
        for episode in range(episodes):
            env.set_seed(seed + episode)
            rollout = env.rollout(steps, policy, break_when_any_done=False)
            instruction = rollout[0]["language_instruction"]
            writer.add_episode({"image": rollout["observation", "image"], "state": rollout["observation", "state"],
                                "actions": rollout["action"]}, task=str(instruction))
    (root / "SMOKE_TEST_DATASET.txt").write_text(SMOKE_NOTE + "\n")
    return root


def smoke_training_batch(root: str | os.PathLike, chunk_size: int = 16) -> TensorDict:
    """Every frame of the smoke dataset with its ``chunk_size``-step action chunk (padded by repeating the last action).

    Reads the parquet files the writer produced (images stored as PNG bytes).
    """
    import io

    import pyarrow.parquet as pq
    from PIL import Image

    root = Path(root)
    tasks = {}
    for line in (root / "meta" / "tasks.jsonl").read_text().splitlines():
        entry = json.loads(line)
        tasks[int(entry["task_index"])] = entry["task"]
    images, states, chunks, pads, instructions = [], [], [], [], []
    for path in sorted((root / "data").rglob("episode_*.parquet")):
        table = pq.read_table(path).to_pydict()
        actions = torch.tensor(np.asarray(table["actions"], dtype=np.float32))
        n = actions.shape[0]
        for t in range(n):
            index = torch.arange(t, t + chunk_size).clamp(max=n - 1)
            chunks.append(actions[index])
            pads.append(torch.arange(t, t + chunk_size) >= n)
            image = table["image"][t]
            image = np.array(Image.open(io.BytesIO(image["bytes"] if isinstance(image, dict) else image)).convert("RGB"))
            images.append(torch.from_numpy(image).permute(2, 0, 1))
            states.append(torch.tensor(np.asarray(table["state"][t], dtype=np.float32)))
            instructions.append(tasks[int(table["task_index"][t])])
    if not images:
        raise FileNotFoundError(f"no episodes under {root / 'data'}")
    return TensorDict({
        "observation": {"image": torch.stack(images), "state": torch.stack(states)},
        ACTION_CHUNK_KEY: torch.stack(chunks), ACTION_IS_PAD_KEY: torch.stack(pads),
        INSTRUCTION_KEY: NonTensorStack(*instructions),
    }, batch_size=[len(images)])


def train_smoke_policy(batch: TensorDict, *, steps: int = 3, image_size: int = 32, lr: float = 1e-3, seed: int = 0):
    """Train a tiny NowWAM (flow head, 4 steps, shift 5, bell-weighted loss) a few steps on ``batch``.

    Tiny random VAE / text encoder / backbone (no downloads); actions and
    state are z-score normalised with the batch's statistics. Returns the
    chained policy (images + instruction -> 29-dim joint chunk), the model and
    the per-step total losses.
    """
    from nowwam.data.normalize import MinMaxNormalize
    from nowwam.modules import NowWAM
    from nowwam.modules.encoders import Flux2LatentEncoder, LatentEncoderModule, Qwen3TextEncoder, TextEncoderModule
    from nowwam.modules.policy import NowWAMActor, make_nowwam_policy
    from nowwam.objectives import NowWAMLoss

    torch.manual_seed(seed)
    action_dim, chunk = batch[ACTION_CHUNK_KEY].shape[-1], batch[ACTION_CHUNK_KEY].shape[-2]
    state_dim = batch[STATE_KEY].shape[-1]
    model = NowWAM.tiny(state_dim=state_dim, head="flow", chunk_size=chunk, action_dim=action_dim,
                        head_kwargs={"num_steps": 4, "shift": 5.0, "loss_weighting": "bell"})
    image_enc = LatentEncoderModule(Flux2LatentEncoder.tiny(), wrist_image_key=None, size=image_size)
    text_enc = TextEncoderModule(Qwen3TextEncoder.tiny(hidden_size=16, head_dim=8, max_length=32))

    def zscore(x: torch.Tensor):
        flat = x.reshape(-1, x.shape[-1])
        mean, std = flat.mean(0), flat.std(0, unbiased=False)
        return mean - std, mean + std

    normalizer = MinMaxNormalize({ACTION_CHUNK_KEY: zscore(batch[ACTION_CHUNK_KEY]), STATE_KEY: zscore(batch[STATE_KEY])})
    with torch.no_grad():
        data = text_enc(image_enc(batch.clone()))
    data = normalizer(data)
    loss_fn = NowWAMLoss(model, generator=torch.Generator().manual_seed(seed))
    optim = torch.optim.AdamW(model.parameters(), lr=lr)
    losses = []
    for step in range(steps):
        index = torch.randperm(data.shape[0], generator=torch.Generator().manual_seed(seed + step))[:8]
        out = loss_fn(data[index])
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optim.zero_grad()
        total.backward()
        optim.step()
        losses.append(float(total.detach()))
    model.eval()
    actor = NowWAMActor(model, normalizer=normalizer, generator=torch.Generator().manual_seed(seed))
    return make_nowwam_policy(actor, image_enc, text_enc), model, losses
