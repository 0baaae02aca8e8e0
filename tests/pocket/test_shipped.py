"""The pocket stack committed in nowwam/pocket/shipped: small, documented, and as good as its manifest says."""
import json

import pytest
import torch

from nowwam.pocket.shipped import HELD_OUT_FILE, SHIPPED_DIR, measure_stack, shipped_stack

FOUND = shipped_stack()


def test_the_stack_is_committed_with_a_manifest_of_how_it_was_built():
    assert FOUND is not None, f"no shipped pocket stack in {SHIPPED_DIR} (rebuild: tutorials/pretrain_pocket.py --ship)"
    folder, manifest = FOUND
    weights = sum(p.stat().st_size for p in folder.rglob("*.safetensors"))
    assert weights <= 5_000_000 and manifest["shipped_bytes"] == weights
    build = manifest["build"]
    assert build["command"].startswith("python tutorials/pretrain_pocket.py") and build["commit"]
    assert build["frames"]["count"] >= 1000 and build["frames"]["tasks"] >= 40 and build["frames"]["render"]["suites"]
    assert (folder / HELD_OUT_FILE).is_file() and manifest["shipped_metrics"]["held_out_frames"] >= 16
    assert manifest["config"]["t2i"]["caption_dropout"] > 0  # trained for classifier-free guidance
    for png in ("samples.png", "reconstructions.png"):
        assert (folder / png).is_file(), png


def test_remeasured_on_its_held_out_frames_it_matches_the_manifest():
    folder, manifest = FOUND
    again = measure_stack(folder)  # through Flux2LatentEncoder / Flux2Backbone / Qwen3TextEncoder.from_pretrained
    for name in ("vae_psnr", "flow_loss_captioned", "flow_loss_null", "flow_loss_wrong_caption"):
        assert again[name] == pytest.approx(manifest["shipped_metrics"][name], rel=2e-3, abs=2e-3), name
    # what the metrics must say for it to be a prior worth adapting
    assert again["vae_psnr"] > manifest["vae"]["psnr_mean_image"] + 5  # it reconstructs, not averages
    assert again["flow_loss_captioned"] < again["flow_loss_null"]  # its caption helps it ...
    assert again["flow_loss_captioned"] < again["flow_loss_wrong_caption"]  # ... and another task's does not


def test_the_tutorial_model_adapts_it_in_float32():
    from nowwam.training import build_model
    from nowwam.training.config import ModelConfig

    folder, manifest = FOUND
    model = build_model(ModelConfig(backbone="flux2", pretrained=str(folder), chunk_size=16, expert_width=64))
    p = next(model.backbone.transformer.parameters())
    assert p.dtype == torch.float32
    from safetensors.torch import load_file

    stored = load_file(str(folder / "transformer" / "diffusion_pytorch_model.safetensors"))
    for name, value in model.backbone.transformer.state_dict().items():
        if name in stored:
            assert torch.equal(value, stored[name].float()), name
    assert json.loads((folder / "transformer" / "config.json").read_text())["num_layers"] == 2
