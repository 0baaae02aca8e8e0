"""Every config field is checked on construction and override, and classified for resume."""
import dataclasses
import math

import pytest

from nowwam.training import ExperimentConfig, OptimConfig, TrainConfig, apply_overrides
from nowwam.training.config import FIELD_RULES, ConfigError, resume_class, resume_conflicts

SECTIONS = {f.name: f.default_factory for f in dataclasses.fields(ExperimentConfig)}  # new sections included


def test_every_field_has_a_rule_and_a_resume_class():
    for name, kind in {**SECTIONS, "config": ExperimentConfig}.items():
        fields = {f.name for f in dataclasses.fields(kind)}
        ruled = set(FIELD_RULES[kind])
        assert fields == ruled, (f"{name}: fields without a rule in FIELD_RULES {sorted(fields - ruled)}, "
                                 f"stale rules {sorted(ruled - fields)}")
        for field in fields:
            assert FIELD_RULES[kind][field].on_resume in ("fatal", "harmless"), (name, field)


def test_defaults_and_presets_are_valid():
    from nowwam.training import PRESETS

    for make in PRESETS.values():
        make().check()


@pytest.mark.parametrize("override, allowed", [
    ("train.steps=-1", "int >= 1"),
    ("train.steps=abc", "int >= 1"),
    ("train.steps=2.5", "int >= 1"),
    ("optim.grad_clip=-1", "> 0"),
    ("optim.grad_clip=0", "> 0"),
    ("train.log_every=0", "int >= 1"),
    ("train.grad_accum=0", "int >= 1"),
    ("train.batch_size=0", "int >= 1"),
    ("optim.warmup_steps=-5", "int >= 0"),
    ("train.ckpt_every=-1", "int >= 0"),
    ("model.expert_width=0", "int >= 1"),
    ("optim.lr=abc", "finite number > 0"),
    ("loss.shift=NaN", "finite number > 0"),
    ("loss.lambda_vis=-1", ">= 0"),
    ("optim.ema_decay=1.5", "< 1"),
    ("optim.betas=[0.9]", "pair"),
    ("model.head=diffusion", "'regression', 'flow'"),
    ("model.backbone=flux3", "registered backbone"),
    ("train.device=gpu", "'cuda:N'"),
    ("train.nonfinite=ignore", "'stop', 'skip'"),
])
def test_bad_override_values_name_the_field_and_the_allowed_range(override, allowed):
    with pytest.raises(ConfigError) as err:
        apply_overrides(ExperimentConfig(), [override])
    field = override.split("=")[0]
    assert f"{field}=" in str(err.value) and allowed in str(err.value), str(err.value)


def test_construction_and_assignment_are_checked_too():
    with pytest.raises(ConfigError, match=r"train.steps=-1: expected an int >= 1"):
        TrainConfig(steps=-1)
    cfg = OptimConfig()
    with pytest.raises(ConfigError, match="optim.lr"):
        cfg.lr = math.nan
    with pytest.raises(ConfigError, match="divisible by train.grad_accum"):
        apply_overrides(ExperimentConfig(), ["train.batch_size=6", "train.grad_accum=4"])
    with pytest.raises(ConfigError, match="needs loss.target_offset"):
        apply_overrides(ExperimentConfig(), ["loss.visual_target=future"])
    with pytest.raises(ConfigError, match=r"unknown config field\(s\) \['model.widht'\]"):
        ExperimentConfig.from_dict({"model": {"widht": 3}})


def test_resume_classes_split_model_changes_from_budgets():
    assert resume_class("model.head") == "fatal" and resume_class("train.steps") == "harmless"
    assert resume_class("train.not_a_field") == "fatal"  # unknown means unsafe
    a, b = ExperimentConfig().to_dict(), ExperimentConfig().to_dict()
    b["model"]["head"], b["train"]["log_every"] = "flow", 7
    fatal, harmless = resume_conflicts(a, b)
    assert fatal == ["model.head: 'regression' -> 'flow'"] and harmless == ["train.log_every: 10 -> 7"]
