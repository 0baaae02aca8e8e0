"""train_libero.py resolves image size, render flags, augmentation and protocol from the preset, never silently."""
import sys

import pytest

@pytest.fixture(scope="module")
def tutorial(train_libero):
    return train_libero


def _config(tutorial, monkeypatch, *argv):
    monkeypatch.setattr(sys, "argv", ["train_libero.py", *argv])
    args, overrides = tutorial.parse_args()
    return args, tutorial.make_config(args, overrides)


def test_defaults_come_from_the_preset(tutorial, monkeypatch):
    args, cfg = _config(tutorial, monkeypatch)
    assert (args.image_size, args.full_render, cfg.data.augment, cfg.eval.protocol) == (64, False, "cached", "standard")
    args, cfg = _config(tutorial, monkeypatch, "--preset", "libero_authors")
    assert (args.image_size, args.full_render, cfg.data.augment, cfg.eval.protocol) == (224, True, "online", "long")
    assert cfg.data.chat_template and cfg.model.expert_style == "mirrored" and cfg.optim.betas == (0.9, 0.95)
    spec = tutorial.encoder_spec(args, cfg.model.backbone, cfg.data.chat_template)
    assert spec.image_size == 224 and spec.use_chat_template


def test_flags_override_the_preset(tutorial, monkeypatch):
    args, cfg = _config(tutorial, monkeypatch, "--preset", "libero_authors", "--image-size", "128", "--no-full-render",
                        "--augment", "cached", "--no-chat-template", "--protocol", "standard", "data.augment_variants=2")
    assert (args.image_size, cfg.data.image_size, args.full_render, cfg.data.render_reflections) == (128, 128, False, False)
    assert (cfg.data.augment, cfg.data.augment_variants, cfg.data.chat_template, cfg.eval.protocol) == ("cached", 2, False, "standard")


def test_a_future_target_turns_the_default_augmentation_off_but_refuses_an_asked_one(tutorial, monkeypatch, capsys):
    _, cfg = _config(tutorial, monkeypatch, "loss.visual_target=future", "loss.target_offset=16")
    assert cfg.data.augment == "none" and "turned off" in capsys.readouterr().out
    _, cfg = _config(tutorial, monkeypatch, "loss.visual_target=future", "loss.target_offset=16", "--augment", "cached")
    assert cfg.data.augment == "cached"  # asked for: training_buffer refuses it by name
    _, cfg = _config(tutorial, monkeypatch, "loss.visual_target=future", "loss.target_offset=16", "data.augment=online")
    assert cfg.data.augment == "online"
    _, cfg = _config(tutorial, monkeypatch)
    assert cfg.data.augment == "cached"
