"""train_libero.py resolves image size, render flags, augmentation and protocol from the preset, never silently."""
import json
import sys

import pytest
import torch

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


# --- the evaluation reads the run's eval section (issue "One benchmark, one score", items 2 and 3) ---------------

def _evaluation_call(tutorial, monkeypatch, tmp_path, cfg, image_size):
    """What ``evaluate_policy`` hands the harness for ``cfg`` (the simulator is not started)."""
    from types import SimpleNamespace

    import nowwam.eval.runner
    import nowwam.viz
    from nowwam.modules import NowWAM
    from nowwam.modules.encoders import Flux2LatentEncoder, Qwen3TextEncoder

    seen = {}

    def fake_evaluate(tasks, results, **kwargs):
        seen.update(kwargs)
        return []

    report = tmp_path / "report.txt"
    report.write_text("")
    monkeypatch.setattr(nowwam.eval.runner, "evaluate", fake_evaluate)
    monkeypatch.setattr(nowwam.viz, "save_report", lambda records, out: {"txt": report})
    args = SimpleNamespace(image_size=image_size, suite="libero_object", tasks=[0], eval_episodes=1, max_steps=None,
                           full_render=False)
    model = NowWAM.tiny()
    tutorial.evaluate_policy(args, model, Flux2LatentEncoder.tiny(), Qwen3TextEncoder.tiny(), None, tmp_path / "eval",
                             cfg=cfg)
    actor = next(m for m in seen["policy"].modules() if type(m).__name__ == "NowWAMActor")
    return seen, actor, model


def test_the_evaluation_of_the_cpu_default_is_unchanged(tutorial, monkeypatch, tmp_path):
    _, cfg = _config(tutorial, monkeypatch)
    seen, actor, model = _evaluation_call(tutorial, monkeypatch, tmp_path, cfg, 64)
    options = seen["env_options"]
    assert (options["image_size"], options["render_size"], options["settle_steps"], seen["execute"]) == (64, 64, 10, 12)
    assert actor.precision == "fp32" and actor.model is model  # evaluated as is, no copy


def test_the_evaluation_reads_precision_render_size_protocol_and_execute_from_the_config(tutorial, monkeypatch,
                                                                                          tmp_path):
    _, cfg = _config(tutorial, monkeypatch, "eval.precision=bf16_fp32_residual", "eval.render_size=128",
                     "eval.chunk_execute=8", "--protocol", "long")
    seen, actor, model = _evaluation_call(tutorial, monkeypatch, tmp_path, cfg, 64)
    options = seen["env_options"]
    assert (options["image_size"], options["render_size"], options["settle_steps"], seen["execute"]) == (64, 128, 30, 8)
    assert actor.precision == "bf16_fp32_residual"
    # the actor casts its model to bf16: a copy, so a periodic evaluation never casts the training run's EMA weights
    assert actor.model is not model and next(model.parameters()).dtype == torch.float32
    summary = json.loads((tmp_path / "eval" / "eval_summary.json").read_text())
    assert (summary["precision"], summary["render_size"], summary["protocol"]) == ("bf16_fp32_residual", 128, "long")


def test_the_authors_preset_evaluates_the_authors_way_by_default(tutorial, monkeypatch):
    _, cfg = _config(tutorial, monkeypatch, "--preset", "libero_authors")
    ev = cfg.eval
    assert (ev.protocol, ev.liberoplus_rollout, ev.precision, ev.liberoplus_task_string) == (
        "long", "stored_state", "bf16_fp32_residual", "verbatim")
    assert cfg.data.encoder_dtype == "bf16" and cfg.model.expert_init_seed == 1234
    assert tutorial.eval_render_size(cfg.data.image_size, ev.render_size) == 256  # LIBERO's rule for 224 px
