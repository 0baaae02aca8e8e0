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
    cfg = apply_overrides(ExperimentConfig(), ["model.chunk_size=4", "eval.chunk_execute=4", "data.normalizer=minmax_clamped",
                                                  *overrides])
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
    assert sorted(p.name for p in path.iterdir()) == ["README.md", "config.json", "model.safetensors", "normalizer.json"]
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


# -- issue 21.5 / 24.3: loaders check what they load, and one portable folder ------------------------------------
def _exported(tmp_path, overrides=()):
    cfg, spec, image, text, model, norm = _setup(overrides)
    path = export_policy(tmp_path / "policy", model, cfg, spec, norm, gripper="unit")
    return path, model, norm


def _edit(path, name, change):
    doc = json.loads((path / name).read_text())
    change(doc)
    (path / name).write_text(json.dumps(doc))


def test_expect_is_checked_against_what_is_built_not_the_stored_copy(tmp_path):
    """21.5: an edited recipe copy in config.json claimed 224 px / chunk 16 while the policy ran at 32 px / chunk 4."""
    path, _, _ = _exported(tmp_path)

    def lie(doc):
        doc["recipe"].update({"data.image_size": 224, "model.chunk_size": 16})

    _edit(path, "config.json", lie)
    with pytest.raises(RecipeMismatchError, match="data.image_size=32 but 224 was requested"):
        NowWAMPolicy.from_pretrained(path, expect={"data.image_size": 224})
    with pytest.raises(RecipeMismatchError, match="model.chunk_size=4 but 16 was requested"):
        NowWAMPolicy.from_pretrained(path, expect={"model.chunk_size": 16})
    assert NowWAMPolicy.from_pretrained(path, expect={"data.image_size": 32}).recipe["model.chunk_size"] == 4


def _set_layers(n):
    def change(doc):
        doc["config"]["model"]["tiny_kwargs"] = {"num_layers": n}
        if doc.get("backbone"):
            doc["backbone"]["config"]["num_layers"] = n
    return change


def test_model_sizes_in_a_policy_config_are_bounded_before_anything_is_built(tmp_path):
    """21.5: a config asking for 100 k layers allocated gigabytes before failing."""
    path, _, _ = _exported(tmp_path)
    _edit(path, "config.json", _set_layers(100_000))
    with pytest.raises(ValueError, match=r"config.json: .*num_layers=100000 is beyond the bound"):
        NowWAMPolicy.from_pretrained(path)


def test_the_safetensors_header_is_compared_with_the_config_before_the_model_is_built(tmp_path, monkeypatch):
    """21.5: the header states every shape; a config that does not fit it is refused with no real build."""
    from nowwam.modules.model import NowWAM

    path, _, _ = _exported(tmp_path)
    _edit(path, "config.json", _set_layers(3))
    built_on = []
    init = NowWAM.__init__

    def spy(self, *args, **kwargs):
        init(self, *args, **kwargs)
        built_on.append(next(self.parameters()).device.type)

    monkeypatch.setattr(NowWAM, "__init__", spy)
    with pytest.raises(ValueError, match=r"model.safetensors do not fit the model .*config.json describes "
                                         r"\(checked before building it\)") as err:
        NowWAMPolicy.from_pretrained(path)
    assert "missing" in str(err.value) and "transformer_blocks.2" in str(err.value)
    assert "cpu" not in built_on, built_on


@pytest.mark.parametrize("change, match", [
    (lambda d: d.update(keys=d["keys"] + ["extra"]), "3 keys but 2 min and 2 max"),
    (lambda d: d.update(low=[d["low"][0][:5], d["low"][1]], high=[d["high"][0][:5], d["high"][1]]),
     "5 dims but the model's is 7"),
    (lambda d: d.update(clamp="five"), "clamp"),
])
def test_normalizer_json_goes_through_the_normalisers_checks(tmp_path, change, match):
    """21.5: normalizer.json was loaded unchecked (keys and bounds zipped, so extra keys were dropped silently)."""
    path, _, _ = _exported(tmp_path)
    _edit(path, "normalizer.json", change)
    with pytest.raises(ValueError, match=match) as err:
        NowWAMPolicy.from_pretrained(path)
    assert "normalizer.json" in str(err.value)


@pytest.mark.parametrize("name, content", [("config.json", "{not json"), ("normalizer.json", "[1, "),
                                           ("model.safetensors", b"\x10\x00\x00\x00\x00\x00\x00\x00{")])
def test_errors_loading_a_policy_folder_name_the_file(tmp_path, name, content):
    """21.5 / 21.7: a broken file in a policy folder raised an error that named no file."""
    path, _, _ = _exported(tmp_path)
    target = path / name
    target.write_bytes(content) if isinstance(content, bytes) else target.write_text(content)
    with pytest.raises(ValueError, match=str(target)):
        NowWAMPolicy.from_pretrained(path)


def _local_stack(root):
    """A pipeline folder like the pocket stack's (transformer, VAE, text encoder, tokenizer), tiny."""
    from nowwam.modules.backbones import make_backbone
    from nowwam.modules.encoders import Flux2LatentEncoder, Qwen3TextEncoder

    Flux2LatentEncoder.tiny(seed=3).save_pretrained(root)
    Qwen3TextEncoder.tiny(hidden_size=16, head_dim=8, hidden_layers=(1, 2, 3), seed=3).save_pretrained(root)
    make_backbone("flux2").save_pretrained(root / "transformer")
    return root


def test_a_policy_from_local_pretrained_parts_loads_after_moving_it_to_another_machine(tmp_path, monkeypatch):
    """24.3 / 21.5: config.json stored absolute paths of the transformer, VAE and text encoder; moved, it did not load.

    The frozen parts come from a local folder, so they are stored in the policy folder and named relative to it; a
    planted ``vae/`` in the working directory is never read.
    """
    stack = _local_stack(tmp_path / "stack")
    cfg = apply_overrides(ExperimentConfig(), ["model.chunk_size=4", "eval.chunk_execute=4", f"model.pretrained={stack}"])
    spec = EncoderSpec(image_size=32, vae=str(stack), text_encoder=str(stack), text_hidden_layers=(1, 2, 3))
    image, text = spec.build()
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    norm = MinMaxNormalize({ACTION_CHUNK_KEY: (-torch.ones(7), torch.ones(7) * 2), STATE_KEY: (torch.zeros(8), torch.ones(8))})
    ref = make_nowwam_policy(NowWAMActor(model, normalizer=norm, generator=torch.Generator().manual_seed(0)),
                             LatentEncoderModule(image, size=32), TextEncoderModule(text))
    want = ref(_obs())[ACTION_CHUNK_KEY]
    path = export_policy(tmp_path / "machine_a" / "policy", model, cfg, spec, norm)
    assert str(tmp_path) not in (path / "config.json").read_text()  # no local absolute path
    # "another machine": the pretrained stack is gone, the folder lives elsewhere, the cwd holds other files
    stack.rename(tmp_path / "stack_gone")
    moved = (tmp_path / "machine_b").mkdir() or path.rename(tmp_path / "machine_b" / "policy")
    planted = _local_stack(tmp_path / "cwd")
    from nowwam.modules.encoders import Flux2LatentEncoder

    Flux2LatentEncoder.tiny(seed=7).save_pretrained(planted)  # a different VAE where "./vae" would point from the cwd
    monkeypatch.chdir(planted)
    got = NowWAMPolicy.from_pretrained(moved)(_obs())[ACTION_CHUNK_KEY]
    assert torch.allclose(want, got, atol=1e-6)


@pytest.mark.parametrize("value", ["/etc/somewhere", "../outside", "./../../outside"])
def test_a_frozen_part_outside_the_policy_folder_is_refused(tmp_path, value):
    """21.5: a config's path is resolved against the policy folder, never the working directory or elsewhere."""
    path, _, _ = _exported(tmp_path)

    def point(doc):
        doc["encoders"]["vae"] = value

    _edit(path, "config.json", point)
    with pytest.raises((ValueError, OSError), match=r"encoders.vae"):
        NowWAMPolicy.from_pretrained(path)
