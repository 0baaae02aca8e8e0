"""The pocket stack round-trips through the loaders a user points at the real FLUX.2 klein."""
import sys
from pathlib import Path

import pytest
import torch

from nowwam.modules.encoders import Flux2LatentEncoder
from nowwam.pocket.build import (
    BUILD_COMMAND,
    TINY_TEXT,
    _text_encoder,
    default_stack_dir,
    find_pocket_stack,
    pocket_weights_tag,
    save_stack,
)
from nowwam.pocket.t2i import T2IConfig, make_transformer
from nowwam.pocket.vae import VAEConfig, make_vae, set_latent_stats
from nowwam.training.bundle import EncoderSpec

from tests.conftest import load_tutorial
from tests.pocket.test_vae import SMALL, smooth_images



def write_stack(cache: Path, seed: int = 0) -> tuple[Path, object, object, object]:
    vae = make_vae(VAEConfig(**SMALL, seed=seed), sample_size=32)
    set_latent_stats(vae, smooth_images(4))
    text_enc = _text_encoder()
    transformer = make_transformer(T2IConfig(num_attention_heads=2, seed=seed), in_channels=128,
                                   text_dim=text_enc.embed_dim)
    meta = {"format": 1, "fingerprint": f"test{seed}", "image_size": 32,
            "text_hidden_layers": list(TINY_TEXT["hidden_layers"]), "text_max_length": TINY_TEXT["max_length"],
            "vae": {"psnr_held_out": 20.0}}
    folder = default_stack_dir(cache)
    save_stack(folder, vae, transformer, text_enc, meta)
    return folder, vae, transformer, text_enc


def test_stack_loads_through_the_user_facing_from_pretrained_paths(tmp_path):
    from diffusers import Flux2KleinPipeline

    from nowwam.training import build_model
    from nowwam.training.config import ModelConfig

    folder, vae, transformer, text_enc = write_stack(tmp_path)
    assert {p.name for p in folder.iterdir()} >= {"model_index.json", "transformer", "vae", "text_encoder",
                                                   "tokenizer", "scheduler", "pocket.json"}
    # what train_libero.py builds from --vae / --text-encoder
    spec = EncoderSpec(backbone="flux2", image_size=32, vae=str(folder), text_encoder=str(folder),
                       text_hidden_layers=tuple(TINY_TEXT["hidden_layers"]), text_max_length=TINY_TEXT["max_length"])
    image_enc, loaded_text = spec.build()
    assert torch.equal(image_enc.vae.bn.running_mean, vae.bn.running_mean)  # data statistics survive the round trip
    pixels = smooth_images(2).float() / 127.5 - 1
    assert torch.allclose(image_enc.encode(pixels), Flux2LatentEncoder(vae.eval()).encode(pixels), atol=1e-6)
    words = ["put the ketchup in the basket", "put the butter in the basket"]
    (a, ma), (b, mb) = loaded_text.encode(words), text_enc.encode(words)
    assert torch.equal(ma, mb) and torch.allclose(a, b, atol=1e-6) and loaded_text.max_length == TINY_TEXT["max_length"]
    # what --pretrained builds (Flux2Backbone.from_pretrained, pipeline layout)
    model = build_model(ModelConfig(backbone="flux2", pretrained=str(folder), chunk_size=4, expert_width=32))
    for name, p in transformer.state_dict().items():
        assert torch.equal(model.backbone.transformer.state_dict()[name], p), name
    # and diffusers' own pipeline runs on it
    pipe = Flux2KleinPipeline.from_pretrained(folder)
    out = pipe(prompt="put the ketchup in the basket", height=32, width=64, num_inference_steps=2,
               text_encoder_out_layers=tuple(TINY_TEXT["hidden_layers"]), max_sequence_length=32, output_type="pt")
    assert out.images.shape == (1, 3, 32, 64)


def test_rebuilding_the_stack_changes_the_latent_cache_tag(tmp_path):
    assert find_pocket_stack(tmp_path) is None and pocket_weights_tag(None) == ""
    folder, *_ = write_stack(tmp_path, seed=0)
    found = find_pocket_stack(tmp_path)
    assert found is not None and found[0] == folder
    tag = pocket_weights_tag(folder)
    write_stack(tmp_path, seed=1)  # replaced in place
    assert tag.startswith("@") and pocket_weights_tag(folder) not in ("", tag)
    assert not folder.with_name(folder.name + ".partial").exists()


def _args(module, monkeypatch, *argv):
    monkeypatch.setattr(sys, "argv", ["train_libero.py", *argv])
    args, overrides = module.parse_args()
    module.make_config(args, overrides)  # as main() does: resolves --image-size from the preset
    return args


def test_train_libero_adapts_the_shipped_stack_by_default_and_another_by_name(tmp_path, monkeypatch, capsys):
    import pytest

    from nowwam.pocket.shipped import SHIPPED_DIR

    module = load_tutorial("train_libero")
    args = _args(module, monkeypatch, "--cache", str(tmp_path))
    meta = module.use_pocket_stack(args)  # no build needed: the committed one
    assert meta is not None and args.pretrained == args.vae == args.text_encoder == str(SHIPPED_DIR)
    assert "adapting the pocket-pretrained" in capsys.readouterr().out

    folder, *_ = write_stack(tmp_path)  # a user's own build, asked for by name
    args = _args(module, monkeypatch, "--pocket", str(folder), "--image-size", "32")
    meta = module.use_pocket_stack(args)
    assert meta is not None and args.pretrained == str(folder)
    spec = module.encoder_spec(args, "flux2", pocket=meta)
    assert spec.text_hidden_layers == (1, 2, 3) and spec.text_max_length == TINY_TEXT["max_length"]

    # a folder that is not a stack, or a stack of another resolution, is an error that names it
    with pytest.raises(SystemExit, match="not a pocket stack"):
        module.use_pocket_stack(_args(module, monkeypatch, "--pocket", str(tmp_path)))
    with pytest.raises(SystemExit, match="for 32 px images"):
        module.use_pocket_stack(_args(module, monkeypatch, "--pocket", str(folder), "--image-size", "64"))

    # the shipped default on a run of another image size (a user's own dataset): random weights, said plainly
    capsys.readouterr()
    args = _args(module, monkeypatch, "--image-size", "16")
    assert module.use_pocket_stack(args) is None and args.pretrained is None
    assert "is for 64 px images" in capsys.readouterr().out

    # explicit weights or --no-pocket leave it alone, and --no-pocket says the weights are random
    for argv in (["--no-pocket"], ["--vae", str(folder)]):
        args = _args(module, monkeypatch, *argv)
        module.use_pocket_stack(args)
        assert args.pretrained is None, argv
    assert "RANDOM weights" in capsys.readouterr().out


def test_ship_stack_writes_half_precision_weights_frames_and_a_manifest_it_measured(tmp_path):
    import json

    from nowwam.pocket.data import PocketFrames
    from nowwam.pocket.shipped import HELD_OUT_FILE, measure_stack, ship_stack, shipped_stack

    folder, vae, transformer, text_enc = write_stack(tmp_path)
    meta = json.loads((folder / "pocket.json").read_text())
    meta["config"] = {"render": {"suites": ["libero_object"]}}
    (folder / "pocket.json").write_text(json.dumps(meta))
    images = torch.cat([smooth_images(6), smooth_images(6).flip(-1)])
    frames = PocketFrames(images, torch.arange(12) % 2, torch.arange(12) // 3,
                          ["put the ketchup in the basket", "put the butter in the basket"], fingerprint="fp")
    dest = ship_stack(folder, tmp_path / "shipped", frames, torch.arange(6, 12), command="pretrain --test",
                      held_out_frames=4)
    found = shipped_stack(dest)
    assert found is not None
    manifest = found[1]
    assert manifest["build"]["command"] == "pretrain --test" and manifest["build"]["commit"]
    assert manifest["build"]["frames"]["count"] == 12 and manifest["shipped_metrics"]["held_out_frames"] == 4
    weights = list(dest.rglob("*.safetensors"))
    assert {w.parent.name for w in weights} >= {"vae", "transformer"} and (dest / HELD_OUT_FILE).is_file()
    from safetensors import safe_open

    with safe_open(str(dest / "vae" / "diffusion_pytorch_model.safetensors"), "pt") as f:
        assert {f.get_tensor(k).dtype for k in f.keys() if f.get_tensor(k).is_floating_point()} == {torch.float16}
    again = measure_stack(dest)
    for name, value in manifest["shipped_metrics"].items():
        if name.startswith(("vae_", "flow_")):
            assert again[name] == pytest.approx(value, rel=1e-5), name
    # the float32 loaders upcast: what the tutorial builds matches the float16-rounded originals
    loaded = Flux2LatentEncoder.from_pretrained(dest)
    assert next(loaded.parameters()).dtype == torch.float32
    for name, p in vae.state_dict().items():
        if p.is_floating_point():
            assert torch.equal(loaded.vae.state_dict()[name], p.half().float()), name


def test_measure_stack_refuses_frames_it_cannot_use(tmp_path):
    from safetensors.torch import save_file

    from nowwam.pocket.shipped import HELD_OUT_FILE, measure_stack

    folder, *_ = write_stack(tmp_path)
    with pytest.raises(FileNotFoundError, match="held-out frames"):
        measure_stack(folder)
    save_file({"images": torch.zeros(2, 3, 32, 64), "task": torch.zeros(2, dtype=torch.long)}, str(folder / HELD_OUT_FILE))
    with pytest.raises(ValueError, match="uint8"):
        measure_stack(folder)
    with pytest.raises(ValueError, match="task indices"):
        measure_stack(folder, torch.zeros(2, 3, 32, 64, dtype=torch.uint8), torch.tensor([0, 3]), ["a", "b"])


def test_random_backbone_keeps_the_pocket_encoders_and_draws_its_architecture_at_random(monkeypatch, capsys):
    """``--random-backbone``: the paper's random-initialisation ablation on the pocket stack."""
    import pytest
    import torch

    from nowwam.modules import NowWAM
    from nowwam.modules.backbones import Flux2Backbone
    from nowwam.pocket.shipped import SHIPPED_DIR

    module = load_tutorial("train_libero")
    args = _args(module, monkeypatch, "--random-backbone")
    meta = module.use_pocket_stack(args)
    assert args.pretrained is None and args.vae == args.text_encoder == str(SHIPPED_DIR)
    assert "RANDOM backbone" in capsys.readouterr().out
    pretrained = Flux2Backbone.from_pretrained(SHIPPED_DIR, state_dim=None).transformer
    assert meta["random_backbone"] == {k: v for k, v in pretrained.config.items() if not k.startswith("_")}
    torch.manual_seed(1)
    drawn = NowWAM.from_config({"tiny_kwargs": meta["random_backbone"]}).backbone.transformer
    theirs, ours = pretrained.state_dict(), drawn.state_dict()
    assert {k: v.shape for k, v in theirs.items()} == {k: v.shape for k, v in ours.items()}  # the same architecture
    assert not any(torch.equal(theirs[k], ours[k]) for k in theirs if theirs[k].numel() > 1 and theirs[k].std() > 0)
    for bad in (["--no-pocket"], ["--pretrained", str(SHIPPED_DIR)], ["--preset", "libero_authors"]):
        with pytest.raises(SystemExit, match="--random-backbone"):
            module.use_pocket_stack(_args(module, monkeypatch, "--random-backbone", *bad))
