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


# --- one source of truth per option set; "authors" renamed to what it selects (issue 22.3 / 22.6) --------------

def _options(key):
    from nowwam.training.config import field_options

    return field_options(key)


def test_option_sets_are_read_from_the_modules_that_interpret_them():
    from typing import get_args

    from nowwam.data.normalize import NORMALIZER_RULES, NORMALIZER_STATISTIC
    from nowwam.envs.liberoplus import TASK_STRINGS
    from nowwam.envs.step_limits import STEP_LIMIT_NAMES
    from nowwam.eval.protocol import EVAL_PROTOCOLS
    from nowwam.modules.action_expert_mirrored import EXPERT_STYLES
    from nowwam.modules.action_heads import FLOW_LOSS_WEIGHTINGS
    from nowwam.modules.backbones.flux2 import ROPE_SLOTS
    from nowwam.objectives.nowwam_loss import SigmaSampling, VisualTarget

    assert _options("model.rope_slots") == ROPE_SLOTS
    assert _options("data.normalizer") == tuple(NORMALIZER_RULES) == tuple(NORMALIZER_STATISTIC)
    assert _options("model.expert_style") == EXPERT_STYLES
    assert _options("model.flow_loss_weighting") == FLOW_LOSS_WEIGHTINGS
    assert _options("loss.visual_target") == get_args(VisualTarget)
    assert _options("loss.sigma_sampling") == get_args(SigmaSampling)
    # defined with the envs they configure; the harness and the config read the same tables
    assert _options("eval.protocol") == tuple(EVAL_PROTOCOLS) == STEP_LIMIT_NAMES
    assert _options("eval.liberoplus_task_string") == TASK_STRINGS
    assert all(p["max_steps"] in STEP_LIMIT_NAMES for p in EVAL_PROTOCOLS.values())


def test_no_option_value_is_named_after_who_used_it():
    for rules in FIELD_RULES.values():
        for name, rule in rules.items():
            assert "authors" not in (rule.check_value.options or ()), name


@pytest.mark.parametrize("key, old, new", [
    ("model.rope_slots", "authors", "edit_reference"),
    ("data.normalizer", "authors", "minmax_clamped"),
    ("eval.protocol", "authors", "long"),
])
def test_old_names_load_with_a_warning_and_resume(key, old, new):
    section, name = key.split(".")
    # an override, a stored config.json, and a resume against a run folder written with the old name
    with pytest.warns(FutureWarning, match=f"{key}='{old}' is a deprecated name; use '{new}'"):
        cfg = apply_overrides(ExperimentConfig(), [f"{key}={old}"])
    assert getattr(getattr(cfg, section), name) == new
    stored = ExperimentConfig().to_dict()
    stored[section][name] = old
    with pytest.warns(FutureWarning):
        assert getattr(getattr(ExperimentConfig.from_dict(stored), section), name) == new
    requested = ExperimentConfig.from_dict({**stored, section: {**stored[section], name: new}}).to_dict()
    assert resume_conflicts(stored, requested) == ([], [])
    # a real change is still one
    other = next(v for v in _options(key) if v != new)
    requested[section][name] = other
    assert resume_conflicts(stored, requested) != ([], [])


def test_a_policy_recorded_with_an_old_name_matches_its_new_name():
    from nowwam.training.recipe import RecipeMismatchError, check_recipe

    check_recipe({"model.rope_slots": "authors", "data.normalizer": "authors"},
                 {"model.rope_slots": "edit_reference", "data.normalizer": "minmax_clamped"})
    with pytest.raises(RecipeMismatchError, match="data.normalizer='authors' but 'minmax'"):
        check_recipe({"data.normalizer": "authors"}, {"data.normalizer": "minmax"})


def test_renamed_values_accepted_where_they_are_interpreted():
    from nowwam.data.normalize import RENAMED_NORMALIZERS
    from nowwam.eval.cli import parse_max_steps
    from nowwam.eval.protocol import protocol_env_options
    from nowwam.modules.backbones import make_backbone

    assert RENAMED_NORMALIZERS == {"authors": "minmax_clamped"}
    with pytest.warns(FutureWarning):
        assert protocol_env_options("authors")["max_steps"] == "long"
    with pytest.warns(FutureWarning):
        assert parse_max_steps("authors") == "long"
    with pytest.warns(FutureWarning):
        assert make_backbone("flux2", rope_slots="authors").rope_slots == "edit_reference"


def test_docs_and_tutorials_use_the_current_names():
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    # the renamed values as a user would write them: an option, a keyword, a config override
    old = re.compile(r"""(?:max[-_]steps|protocol|normalizer|rope_slots)["']?\s*[=:]?\s*["']?authors\b""")
    files = [*sorted((root / "docs").glob("*.md")), *sorted((root / "tutorials").glob("*.py"))]
    hits = [f"{p.relative_to(root)}:{i}" for p in files for i, line in enumerate(p.read_text().splitlines(), 1)
            if old.search(line)]
    assert not hits, f"old option names in {hits}"


# --- how a policy is evaluated travels in its config (issue "One benchmark, one score", items 2, 3 and 5) -----------

def test_the_evaluation_fields_and_their_defaults():
    from nowwam.envs.liberoplus import ROLLOUTS
    from nowwam.modules.precision import PRECISIONS
    from nowwam.training.config import EvalConfig, field_options

    ev = EvalConfig()
    assert (ev.precision, ev.render_size, ev.liberoplus_rollout) == ("fp32", None, None)
    assert field_options("eval.precision") == PRECISIONS
    assert field_options("eval.liberoplus_rollout") == tuple(ROLLOUTS)
    for override, allowed in (("eval.precision=fp16", "'fp32', 'bf16', 'bf16_fp32_residual'"),
                              ("eval.render_size=4", "None or an int >= 8"),
                              ("eval.liberoplus_rollout=perturbed", "None or one of 'stored_state', 'perturbed_robot'")):
        with pytest.raises(ConfigError) as err:
            apply_overrides(ExperimentConfig(), [override])
        assert override.split("=")[0] + "=" in str(err.value) and allowed in str(err.value), str(err.value)
    cfg = apply_overrides(ExperimentConfig(), ["eval.render_size=256", "eval.liberoplus_rollout=stored_state",
                                               "eval.precision=bf16", "model.expert_init_seed=1234"])
    assert (cfg.eval.render_size, cfg.eval.liberoplus_rollout, cfg.eval.precision) == (256, "stored_state", "bf16")
    assert cfg.model.expert_init_seed == 1234
    assert apply_overrides(cfg, ["eval.render_size=none"]).eval.render_size is None
    # saved with the config (a run's config.json, a policy folder's "eval" section) and read back
    assert ExperimentConfig.from_dict(cfg.to_dict()).eval == cfg.eval
    # how a policy is evaluated, not what it is: a resumed run may change it; the init seed changes the model
    assert resume_class("eval.precision") == resume_class("eval.render_size") == "harmless"
    assert resume_class("model.expert_init_seed") == "fatal"


def test_executing_more_actions_than_a_chunk_holds_is_refused_naming_both():
    from nowwam.training.config import EvalConfig, ModelConfig

    with pytest.raises(ConfigError, match=r"eval.chunk_execute=12 exceeds model.chunk_size=8"):
        apply_overrides(ExperimentConfig(), ["model.chunk_size=8"])  # the default execute 12 with chunk 8
    with pytest.raises(ConfigError, match=r"eval.chunk_execute=17 exceeds model.chunk_size=16"):
        ExperimentConfig(eval=EvalConfig(chunk_execute=17))
    with pytest.raises(ConfigError, match=r"eval.chunk_execute=12 exceeds model.chunk_size=4"):
        ExperimentConfig.from_dict({"model": {"chunk_size": 4}})
    # the whole chunk is allowed (robocasa_authors executes all 16)
    assert ExperimentConfig(model=ModelConfig(chunk_size=8), eval=EvalConfig(chunk_execute=8)).eval.chunk_execute == 8
    assert apply_overrides(ExperimentConfig(), ["model.chunk_size=8", "eval.chunk_execute=8"]).model.chunk_size == 8
