"""The policy end to end: images + instruction + state -> action chunk, in a TorchRL rollout."""
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.envs.transforms import InitTracker
from torchrl.modules import MultiStepActorWrapper

from nowwam.keys import IMAGE_KEY
from nowwam.modules import NowWAM
from nowwam.modules.encoders import (
    Flux2LatentEncoder,
    LatentEncoderModule,
    Qwen3TextEncoder,
    TextEncoderModule,
    ZImageLatentEncoder,
)
from nowwam.modules.policy import NowWAMActor, make_nowwam_policy

IMAGE_SHAPE = (3, 32, 64)  # one pre-concatenated two-camera frame


def tiny_policy(backbone_name: str, action_dim: int = 4, state_dim: int = 6, chunk: int = 16):
    model = NowWAM.tiny(backbone_name, state_dim=state_dim, action_dim=action_dim, chunk_size=chunk).eval()
    d = model.backbone.text_dim
    if backbone_name == "flux2":
        image = Flux2LatentEncoder.tiny()
        text = Qwen3TextEncoder.tiny(hidden_size=d // 3, head_dim=8, hidden_layers=(1, 2, 3), max_length=24)
    else:
        image = ZImageLatentEncoder.tiny()
        text = Qwen3TextEncoder.tiny(hidden_size=d, head_dim=8, hidden_layers=(-2,), max_length=24)
    encoders = [LatentEncoderModule(image, image_key=IMAGE_KEY, wrist_image_key=None), TextEncoderModule(text)]
    return model, make_nowwam_policy(NowWAMActor(model, generator=torch.Generator().manual_seed(0)), *encoders)


def test_policy_writes_chunk_and_next_action(backbone_name):
    _, policy = tiny_policy(backbone_name)
    env = ToyVLAEnv(batch_size=[2], image_shape=IMAGE_SHAPE, seed=0)
    td = policy(env.reset())
    assert td["vla_action", "chunk"].shape == (2, 16, 4)
    torch.testing.assert_close(td["action"], td["vla_action", "chunk"][:, 0])
    assert td["observation", "latent"].ndim == 4
    assert td["observation", "text_mask"].any(-1).all()


def test_policy_runs_under_no_grad_and_unbatched(backbone_name):
    _, policy = tiny_policy(backbone_name)
    env = ToyVLAEnv(image_shape=IMAGE_SHAPE, seed=0)  # batch_size [] : a single env
    with torch.no_grad():
        td = policy(env.reset())
    assert td["vla_action", "chunk"].shape == (16, 4)
    assert not td["vla_action", "chunk"].requires_grad


def test_chunk_execution_replans_every_12_steps(backbone_name):
    model, policy = tiny_policy(backbone_name)
    calls = []
    actor = policy[-1]
    actor.register_forward_hook(lambda m, i, o: calls.append(o["vla_action", "chunk"].clone()))
    wrapped = MultiStepActorWrapper(policy, n_steps=16, replan_interval=12)
    env = TransformedEnv(ToyVLAEnv(batch_size=[2], image_shape=IMAGE_SHAPE, seed=0), InitTracker())
    with torch.no_grad():
        rollout = env.rollout(30, wrapped)
    assert rollout["action"].shape == (2, 30, 4)
    assert len(calls) == 3  # at t = 0, 12, 24
    # the executed actions are the first 12 of each planned chunk, in order
    torch.testing.assert_close(rollout["action"][:, :12], calls[0][:, :12])
    torch.testing.assert_close(rollout["action"][:, 12:24], calls[1][:, :12])
    torch.testing.assert_close(rollout["action"][:, 24:30], calls[2][:, :6])


def test_actor_normalizers_and_errors():
    class Scale:
        def normalize(self, key, x):
            assert key == ("observation", "state")
            return x / 2

        def unnormalize(self, key, x):
            assert key == ("vla_action", "chunk")
            return x * 10

    model = NowWAM.tiny(chunk_size=4).eval()
    for p in model.expert.parameters():  # open the adaLN gates: the chunk must depend on the state
        torch.nn.init.normal_(p, std=0.2)
    obs = {
        "latent": torch.randn(2, 128, 2, 4),
        "state": torch.randn(2, 8),
        "text_embeds": torch.randn(2, 5, 48),
        "text_mask": torch.ones(2, 5, dtype=torch.bool),
    }
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    scaled = NowWAMActor(model, normalizer=Scale(), generator=g())(TensorDict({"observation": obs}, [2]))
    halved = dict(obs, state=obs["state"] / 2)  # what the model must have seen
    manual = NowWAMActor(model, generator=g())(TensorDict({"observation": halved}, [2]))
    torch.testing.assert_close(scaled["vla_action", "chunk"], manual["vla_action", "chunk"] * 10)
    raw = NowWAMActor(model, generator=g())(TensorDict({"observation": obs}, [2]))
    assert not torch.allclose(raw["vla_action", "chunk"], manual["vla_action", "chunk"])
    with pytest.raises(KeyError, match="text_embeds"):
        NowWAMActor(model)(TensorDict({"observation": {k: v for k, v in obs.items() if k != "text_embeds"}}, [2]))
    bad = dict(obs, state=torch.randn(3, 8))
    with pytest.raises(ValueError, match="batch"):
        NowWAMActor(model)(TensorDict({"observation": bad}, []))
