"""A small real policy + camera env for the viz tests (no simulator).

The policy is the real chain (tiny FLUX.2 VAE -> latent, tiny Qwen3 -> text features,
tiny NowWAM actor); the env is the harness's fake LIBERO env with two cameras added.
"""
import sys
from pathlib import Path

import torch
from torchrl.data import Composite, Unbounded

sys.path.insert(0, str(Path(__file__).parents[1] / "eval"))
from fake_env import FakeLiberoEnv  # noqa: E402

from nowwam.modules import NowWAM  # noqa: E402
from nowwam.modules.encoders import Flux2LatentEncoder, LatentEncoderModule, Qwen3TextEncoder, TextEncoderModule  # noqa: E402
from nowwam.modules.policy import NowWAMActor, make_nowwam_policy  # noqa: E402

SIZE = 32  # per camera: a 2 x 4 latent token grid with the tiny 16x VAE


class CameraEnv(FakeLiberoEnv):
    """The fake env plus agent-view and wrist cameras showing a moving bright square."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        spec = self.observation_spec["observation"]
        spec["image"] = Unbounded(shape=(3, SIZE, SIZE), dtype=torch.uint8)
        spec["wrist_image"] = Unbounded(shape=(3, SIZE, SIZE), dtype=torch.uint8)

    def _obs(self, success):
        out = super()._obs(success)
        image = torch.full((3, SIZE, SIZE), 40, dtype=torch.uint8)
        x = (4 * self._t) % (SIZE - 8)
        image[:, 8:16, x : x + 8] = 255
        out["observation", "image"] = image
        out["observation", "wrist_image"] = image.flip(-1)
        return out


def camera_env_fn(task, **env_options):
    return CameraEnv(**{**env_options, **task.options})


def tiny_policy(head="regression", seed=0):
    torch.manual_seed(seed)
    model = NowWAM.tiny(head=head).eval()
    text = Qwen3TextEncoder.tiny(hidden_size=16, head_dim=8, max_length=32)
    actor = NowWAMActor(model, generator=torch.Generator().manual_seed(0))
    policy = make_nowwam_policy(actor, LatentEncoderModule(Flux2LatentEncoder.tiny(), size=SIZE), TextEncoderModule(text))
    return policy, model
