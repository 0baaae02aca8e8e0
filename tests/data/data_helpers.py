"""Helpers for the data tests: small episodes written in the real on-disk layouts."""
from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import torch

from nowwam.data import LeRobotWriter


def make_episode(length: int, seed: int, size: int = 16, smooth: bool = False, action_dim: int = 7) -> dict[str, torch.Tensor]:
    """One episode in LeRobot LIBERO feature names (images HWC uint8)."""
    g = torch.Generator().manual_seed(seed)
    if smooth:  # gradients + a moving square: what lossy codecs are made for
        yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
        base = torch.stack([xx * 255 // size, yy * 255 // size, (xx + yy) * 127 // size], -1)
        imgs = base.unsqueeze(0).repeat(length, 1, 1, 1)
        for t in range(length):
            o = (t * 2) % (size // 2)
            imgs[t, o : o + size // 4, o : o + size // 4] = torch.tensor([250, 20, 20])
        image = imgs.to(torch.uint8)
        wrist = image.flip(1).contiguous()
    else:
        image = torch.randint(0, 256, (length, size, size, 3), generator=g, dtype=torch.uint8)
        wrist = torch.randint(0, 256, (length, size, size, 3), generator=g, dtype=torch.uint8)
    return {
        "image": image,
        "wrist_image": wrist,
        "state": torch.randn(length, 8, generator=g),
        "actions": torch.randn(length, action_dim, generator=g),
    }


def four_episodes() -> list[tuple[dict, str]]:
    """Four episodes: normal, shorter than a chunk, single-step, and another task."""
    return [
        (make_episode(20, 0), "pick up the bowl"),
        (make_episode(5, 1), "pick up the bowl"),
        (make_episode(1, 2), "put the cup on the plate"),
        (make_episode(17, 3), "put the cup on the plate"),
    ]


def write_lerobot(root: Path, episodes, camera_features=("image", "wrist_image"), **kwargs) -> Path:
    with LeRobotWriter(root, fps=10, camera_features=list(camera_features), **kwargs) as w:
        for frames, task in episodes:
            w.add_episode(frames, task)
    return root


def write_libero_hdf5(path: Path, instruction: str, demos: list[dict[str, np.ndarray]]) -> Path:
    """A raw LIBERO demo file (``data/demo_i/obs/...``, ``problem_info`` attr)."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"problem_name": "libero_tabletop_manipulation", "domain_name": "robosuite",
                                                 "language_instruction": instruction})
        data.attrs["bddl_file_name"] = "x.bddl"
        data.attrs["env_args"] = json.dumps({"env_name": "Libero_Tabletop_Manipulation"})
        for i, d in enumerate(demos):
            g = data.create_group(f"demo_{i}")
            g.create_dataset("actions", data=d["actions"])
            g.create_dataset("rewards", data=np.zeros(len(d["actions"])))
            g.create_dataset("dones", data=np.zeros(len(d["actions"]), dtype=np.uint8))
            for k, v in d.items():
                if k != "actions":
                    g.create_dataset(f"obs/{k}", data=v)
    return path


def make_demo(length: int, seed: int, size: int = 12) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "actions": rng.standard_normal((length, 7)),
        "agentview_rgb": rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
        "eye_in_hand_rgb": rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
        "ee_pos": rng.standard_normal((length, 3)),
        "ee_ori": rng.standard_normal((length, 3)),
        "gripper_states": rng.standard_normal((length, 2)),
        "joint_states": rng.standard_normal((length, 7)),
    }
