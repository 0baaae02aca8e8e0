"""The shareable policy folder and the recipe fields stored in bundles."""
from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from nowwam.data import MinMaxNormalize
from nowwam.data.normalize import NORMALIZER_RULES
from nowwam.keys import ACTION_CHUNK_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY
from nowwam.modules.encoders import LatentEncoderModule, TextEncoderModule
from nowwam.eval.policies import with_gripper_convention
from nowwam.modules.policy import NowWAMActor, make_nowwam_policy
from nowwam.training import apply_overrides, build_model
from nowwam.training.bundle import EncoderSpec
from nowwam.training.config import ExperimentConfig
from nowwam.training.export import NowWAMPolicy, export_policy
from nowwam.training.recipe import RecipeMismatchError


def _setup(overrides=()):
    cfg = apply_overrides(ExperimentConfig(), ["model.chunk_size=4", "data.normalizer=minmax_clamped", *overrides])
    spec = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3),
                       use_chat_template=True)
    image, text = spec.build()
    torch.manual_seed(0)
    model = build_model(cfg.model, text_dim=text.embed_dim).eval()
    norm = MinMaxNormalize({ACTION_CHUNK_KEY: (-torch.ones(7), torch.ones(7) * 2), STATE_KEY: (torch.zeros(8), torch.ones(8))},
                           **NORMALIZER_RULES["minmax_clamped"])
    return cfg, spec, image, text, model, norm


def _obs():
    g = torch.Generator().manual_seed(1)
    return TensorDict({IMAGE_KEY: torch.randint(0, 256, (2, 3, 40, 40), generator=g, dtype=torch.uint8),
                       WRIST_IMAGE_KEY: torch.randint(0, 256, (2, 3, 40, 40), generator=g, dtype=torch.uint8),
                       STATE_KEY: torch.rand(2, 8, generator=g),
                       "language_instruction": ["pick up the bowl", "open the drawer"]}, [2])


@pytest.mark.parametrize("style", ["generic", "mirrored"])
def test_export_then_from_pretrained_gives_the_same_actions(tmp_path, style):
    cfg, spec, image, text, model, norm = _setup([f"model.expert_style={style}", "model.rope_slots=edit_reference"])
    path = export_policy(tmp_path / "policy", model, cfg, spec, norm, gripper={"convention": "unit", "index": 6})
    assert sorted(p.name for p in path.iterdir()) == ["config.json", "model.safetensors", "normalizer.json"]
    meta = json.loads((path / "config.json").read_text())
    assert meta["recipe"]["model.expert_style"] == style and meta["recipe"]["data.chat_template"] is True
    assert meta["recipe"]["data.normalizer"] == "minmax_clamped" and meta["recipe"]["data.gripper"] == "unit"
    assert meta["gripper"] == {"convention": "unit", "index": 6}
    ref = make_nowwam_policy(NowWAMActor(model, normalizer=norm, generator=torch.Generator().manual_seed(0)),
                             LatentEncoderModule(image, size=32), TextEncoderModule(text))
    ref = with_gripper_convention(ref, "unit", 6)  # what the bundle's evaluation path sends to env.step
    loaded = NowWAMPolicy.from_pretrained(path)
    assert loaded.module[2].normalizer.clamp == 5.0 and loaded.module[1].encoder.use_chat_template
    a = ref(_obs())[ACTION_CHUNK_KEY]
    b = loaded(_obs())[ACTION_CHUNK_KEY]
    assert a.shape == (2, 4, 7) and torch.allclose(a, b, atol=1e-6)
    assert set(b[..., 6].unique().tolist()) <= {-1.0, 1.0}  # the simulator's gripper command, exactly +-1


def test_recipe_mismatch_and_incomplete_folder_are_clear_errors(tmp_path):
    cfg, spec, _, _, model, norm = _setup()
    path = export_policy(tmp_path / "p", model, cfg, spec, norm)
    with pytest.raises(RecipeMismatchError, match="data.image_size=32 but 224 was requested"):
        NowWAMPolicy.from_pretrained(path, expect={"data.image_size": 224, "data.render_reflections": None})
    NowWAMPolicy.from_pretrained(path, expect={"data.image_size": 32})
    (path / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors is missing"):
        NowWAMPolicy.from_pretrained(path)
    with pytest.raises(FileNotFoundError, match="config.json not found"):
        NowWAMPolicy.from_pretrained(tmp_path)


def test_run_folder_bundle_stores_and_checks_the_recipe(tmp_path):
    from nowwam.training.bundle import load_policy_bundle, write_policy_bundle
    from nowwam.training.checkpoint import save_checkpoint

    cfg, spec, _, _, model, norm = _setup(["model.rope_slots=edit_reference"])
    write_policy_bundle(tmp_path, cfg, spec, gripper="pm1")
    state = {"loss": {f"model.{k}": v for k, v in model.state_dict().items()}, "ema": None,
             "extra": {"normalizer": norm.state_dict()}}
    save_checkpoint(state, tmp_path / "checkpoints", 1, 2)
    policy, info = load_policy_bundle(tmp_path, expect={"data.image_size": None})
    assert info["recipe"]["model.rope_slots"] == "edit_reference" and info["recipe"]["data.gripper"] == "pm1"
    with pytest.raises(RecipeMismatchError, match="data.render_reflections=True but False was requested"):
        load_policy_bundle(tmp_path, expect={"data.render_reflections": False})
