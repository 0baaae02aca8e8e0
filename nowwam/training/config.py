"""Typed training configs with ``section.field=value`` command-line overrides.

Every field is checked on assignment (construction and overrides included)
against its rule in :data:`FIELD_RULES`, which also classifies it for resume
(``fatal``: changes the model, objective or data; ``harmless``: budgets,
cadences, logging, memory knobs). A new field needs one line there; a test
fails for any field without one.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Sequence, get_args

from nowwam.data.augment_robocasa import AUGMENT_RECIPES
from nowwam.data.normalize import NORMALIZER_RULES, RENAMED_NORMALIZERS
from nowwam.data.online_augment import AUGMENT_MODES
from nowwam.envs.liberoplus import ROLLOUTS, TASK_STRINGS
from nowwam.envs.protocol import EVAL_PROTOCOLS, RENAMED_PROTOCOLS
from nowwam.modules.action_expert_mirrored import EXPERT_INITS, EXPERT_STYLES
from nowwam.modules.action_heads import ACTION_HEADS, FLOW_LOSS_WEIGHTINGS
from nowwam.modules.precision import PRECISIONS
from nowwam.modules.backbones.flux2 import RENAMED_ROPE_SLOTS, ROPE_SLOTS
from nowwam.objectives.nowwam_loss import SigmaSampling, VisualTarget
from nowwam.policy_folder.spec import ENCODER_DTYPES
from nowwam.training.config_rules import (
    FATAL,
    HARMLESS,
    ConfigError,
    FieldRule,
    boolean,
    choice,
    choice_from,
    fatal,
    harmless,
    instance_of,
    index_list,
    integer,
    mapping,
    optional,
    pair,
    real,
    text,
)
from nowwam.training.errors import NONFINITE_POLICIES
from nowwam.training.lr_schedule import LR_SCHEDULES
from nowwam.training.parallel import PARALLEL_MODES
from nowwam.training.run_dir import USED_OUT_DIR_POLICIES

__all__ = [
    "ModelConfig",
    "LossConfig",
    "OptimConfig",
    "TrainConfig",
    "DataConfig",
    "EvalConfig",
    "ExperimentConfig",
    "apply_overrides",
    "canonical_value",
    "config_diff",
    "field_options",
    "resume_conflicts",
    "ConfigError",
    "FIELD_RULES",
    "PRESETS",
]


class _Checked:
    """Checks every assignment of a dataclass field against :data:`FIELD_RULES`."""

    def __setattr__(self, name: str, value: Any) -> None:
        rule = _rule_of(type(self), name)
        if rule is not None:
            value = rule.check(f"{_section_name(type(self))}.{name}", value)
        super().__setattr__(name, value)


@dataclass
class ModelConfig(_Checked):
    """What network to build (see :func:`nowwam.training.build_model`)."""

    backbone: str = "flux2"  #: "flux2" | "zimage"
    pretrained: str | None = None  #: local diffusers folder or hub id; None = tiny random
    keep_double: int | None = None  #: FLUX.2 pruning (authors: 5)
    keep_single: int | None = None  #: FLUX.2 pruning (authors: 10)
    keep_layers: int | None = None  #: Z-Image pruning
    tiny_kwargs: dict = field(default_factory=dict)  #: config overrides of the tiny random backbone
    expert_width: int = 32
    head: str = "regression"  #: "regression" | "flow"
    flow_steps: int = 4
    flow_shift: float = 5.0
    flow_loss_weighting: str = "none"  #: flow head: "none" | "bell" (authors' RoboCasa: a bell over the shifted sigma)
    action_dim: int = 7
    chunk_size: int = 16
    state_dim: int = 8
    gradient_checkpointing: bool = False
    expert_style: str = "generic"  #: "generic" | "mirrored" (authors: FLUX.2 block types 1:1)
    expert_init: str = "random"  #: "random" | "backbone" (authors: resized from the backbone's weights)
    #: seed of the mirrored expert's seeded draw (action encoder and head; with expert_init="backbone" the
    #: proprio encoder too); the authors' training/initialization.py draws with 1234
    expert_init_seed: int = 0
    rope_slots: str = "sequence"  #: ROPE_SLOTS: "sequence" | "edit_reference" (FLUX.2: image at T=10, action k at (2, k, 0, 0))


@dataclass
class LossConfig(_Checked):
    """Options of :class:`~nowwam.objectives.NowWAMLoss`."""

    visual_target: str = "current"
    target_offset: int | None = None
    sigma_sampling: str = "shifted"
    shift: float = 0.25
    visual_loss: bool = True
    lambda_vis: float = 0.5
    lambda_act: float = 1.0


@dataclass
class OptimConfig(_Checked):
    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 0
    schedule: str = "constant"  #: "constant" | "cosine" (after warm-up)
    min_lr_ratio: float = 0.0  #: cosine floor as a fraction of lr
    grad_clip: float = 1.0
    ema_decay: float | None = 0.9999  #: None disables EMA
    warmup_offset: int = 1  #: warm-up factor (step + offset) / warmup_steps (authors: 0, i.e. step / 2110)
    #: the generative backbone's learning rate as a fraction of ``lr`` (1: one rate for all, the authors'); below 1
    #: a pretrained prior moves less than the freshly initialised action expert
    backbone_lr_scale: float = 1.0


@dataclass
class TrainConfig(_Checked):
    steps: int = 1000
    batch_size: int = 8  #: global batch (split across ranks)
    grad_accum: int = 1
    seed: int = 0
    device: str = "auto"  #: "auto" | "cpu" | "cuda"
    bf16: bool = True  #: autocast on CUDA only
    log_every: int = 10
    ckpt_every: int = 200
    keep_last: int = 3
    out_dir: str = "outputs/run"
    eval_every: int = 0  #: 0 disables the periodic evaluation hook
    resume: bool = True  #: continue from the newest checkpoint in out_dir
    used_out_dir: str = "refuse"  #: resume=false in a folder with checkpoints: "refuse" | "move_aside"
    nonfinite: str = "stop"  #: on a NaN/inf loss or gradient norm: "stop" (raise) | "skip" the step
    max_nonfinite_skips: int = 10  #: with nonfinite="skip": stop after this many skipped steps in a row
    parallel: str = "ddp"  #: with torchrun: "ddp" (replicated weights, all-reduced gradients) | "fsdp" (FSDP2, sharded)


@dataclass
class DataConfig(_Checked):
    """What the policy's inputs look like: images, prompt, normalisation (stored in the policy bundle)."""

    image_size: int = 224  #: side of each camera fed to the VAE
    augment: str = "none"  #: "none" | "online" (augment + encode every batch) | "cached" (K variants per frame)
    augment_variants: int = 4  #: K of augment="cached"
    augment_p: float = 0.65  #: per-sample augmentation probability
    pad_zero_dims: int = 0  #: leading action dims zeroed on padded chunk steps after normalising (authors' RoboCasa: 6)
    augment_recipe: str = "libero"  #: AUGMENT_RECIPES: "libero" (ImageAugment at 224) | "robocasa" (RoboCasaAugment)
    normalizer: str = "minmax"  #: NORMALIZER_RULES: "minmax" (constant dim -> 0, no clamp) | "minmax_clamped" (clamp [-5, 5], range < 1e-4 -> x - min) | "zscore" | "zscore_clamped" (clip [-5, 5])
    state_norm_dims: list | None = None  #: state dims the normaliser touches (None: all; authors' RoboCasa: 0, 1, 2, 9, 10, 11)
    chat_template: bool = False  #: wrap prompts in the Qwen chat template (one user message, generation prompt, no thinking)
    render_reflections: bool = True  #: MuJoCo render flags the training frames were rendered with
    encoder_dtype: str = "fp32"  #: ENCODER_DTYPES: weight dtype of the frozen VAE and text encoder ("bf16": the authors')


@dataclass
class EvalConfig(_Checked):
    """How a policy is evaluated (recorded with the results)."""

    protocol: str = "standard"  #: EVAL_PROTOCOLS: "standard" (10 settle; 220/280/300/520) | "long" (30 settle; 400, 700 for libero_10)
    liberoplus_task_string: str = "stripped"  #: "stripped" (file-name suffix removed) | "verbatim" (as the authors passed it)
    chunk_execute: int = 12  #: actions executed per chunk (at most model.chunk_size)
    precision: str = "fp32"  #: PRECISIONS: "fp32" | "bf16" | "bf16_fp32_residual" (the authors' scored path)
    #: side the benchmark renders at before resizing to data.image_size; None: the benchmark's rule from the
    #: image size (LIBERO: 256 for a 224-px policy, else the image size itself)
    render_size: int | None = None
    #: how a LIBERO-Plus episode starts (ROLLOUTS); None: the protocol's own ("long" -> "stored_state")
    liberoplus_rollout: str | None = None


@dataclass
class ExperimentConfig(_Checked):
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> "ExperimentConfig":
        """Checks that involve several fields (each field is checked when set)."""
        tc, lc = self.train, self.loss
        if tc.batch_size % tc.grad_accum:
            raise ConfigError(f"train.batch_size={tc.batch_size} must be divisible by train.grad_accum={tc.grad_accum}")
        if lc.visual_target in ("future", "past") and lc.target_offset is None:
            raise ConfigError(f"loss.visual_target={lc.visual_target!r} needs loss.target_offset (an int >= 1)")
        if lc.visual_target not in ("future", "past") and lc.target_offset is not None:
            raise ConfigError(f"loss.target_offset={lc.target_offset} only applies to loss.visual_target "
                              f"'future' or 'past', not {lc.visual_target!r}")
        # the one place this is checked: a policy cannot execute actions its chunk does not hold
        if self.eval.chunk_execute > self.model.chunk_size:
            raise ConfigError(f"eval.chunk_execute={self.eval.chunk_execute} exceeds model.chunk_size="
                              f"{self.model.chunk_size}: a chunk holds only {self.model.chunk_size} actions")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ExperimentConfig":
        """Inverse of :meth:`to_dict`; an unknown section or field raises :class:`ConfigError`."""
        sections = {f.name: f.default_factory for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(sections))
        if unknown:
            raise ConfigError(f"unknown config section(s) {unknown}; expected {sorted(sections)}")
        out = {}
        for name, kind in sections.items():
            values = dict(d.get(name, {}))
            names = [f.name for f in dataclasses.fields(kind)]
            extra = sorted(set(values) - set(names))
            if extra:
                raise ConfigError(f"unknown config field(s) {[f'{name}.{k}' for k in extra]}; {name} has: "
                                  f"{', '.join(names)}")
            out[name] = kind(**values)
        return cls(**out)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


def _backbone_names():
    from nowwam.modules.backbones import BACKBONES

    return BACKBONES


_SECTIONS: dict[type, str] = {
    ModelConfig: "model", LossConfig: "loss", OptimConfig: "optim", TrainConfig: "train", DataConfig: "data",
    EvalConfig: "eval", ExperimentConfig: "config",
}

_steps = integer(lo=1)
_cadence = integer(lo=0)  # 0 disables

#: One rule per field: its allowed values and its resume class (``fatal``: changes the
#: model, objective or data, so a run folder holding another value cannot be resumed with
#: it; ``harmless``: budgets, cadences, logging, precision and memory knobs).
FIELD_RULES: dict[type, dict[str, FieldRule]] = {
    ModelConfig: {
        "backbone": fatal(choice_from("a registered backbone family ('flux2', 'zimage', ...)", _backbone_names)),
        "pretrained": fatal(optional(text())),
        "keep_double": fatal(optional(integer(lo=0))),
        "keep_single": fatal(optional(integer(lo=0))),
        "keep_layers": fatal(optional(integer(lo=1))),
        "tiny_kwargs": fatal(mapping()),
        "expert_width": fatal(integer(lo=1)),
        "head": fatal(choice(*ACTION_HEADS)),
        "flow_steps": fatal(integer(lo=1)),
        "flow_shift": fatal(real(lo=0.0, lo_open=True)),
        "flow_loss_weighting": fatal(choice(*FLOW_LOSS_WEIGHTINGS)),
        "action_dim": fatal(integer(lo=1)),
        "chunk_size": fatal(integer(lo=1)),
        "state_dim": fatal(optional(integer(lo=0))),
        "gradient_checkpointing": harmless(boolean()),
        "expert_style": fatal(choice(*EXPERT_STYLES)),
        "expert_init": fatal(choice(*EXPERT_INITS)),
        "expert_init_seed": fatal(integer(lo=0)),
        "rope_slots": fatal(choice(*ROPE_SLOTS, renamed=RENAMED_ROPE_SLOTS)),
    },
    LossConfig: {
        "visual_target": fatal(choice(*get_args(VisualTarget))),
        "target_offset": fatal(optional(integer(lo=1))),
        "sigma_sampling": fatal(choice(*get_args(SigmaSampling))),
        "shift": fatal(real(lo=0.0, lo_open=True)),
        "visual_loss": fatal(boolean()),
        "lambda_vis": fatal(real(lo=0.0)),
        "lambda_act": fatal(real(lo=0.0)),
    },
    OptimConfig: {
        "lr": fatal(real(lo=0.0, lo_open=True)),
        "weight_decay": fatal(real(lo=0.0)),
        "betas": fatal(pair(real(lo=0.0, hi=1.0, hi_open=True))),
        "warmup_steps": fatal(integer(lo=0)),
        "schedule": fatal(choice(*LR_SCHEDULES)),
        "min_lr_ratio": fatal(real(lo=0.0, hi=1.0)),
        "grad_clip": fatal(real(lo=0.0, lo_open=True)),
        "ema_decay": fatal(optional(real(lo=0.0, hi=1.0, lo_open=True, hi_open=True))),
        "warmup_offset": fatal(integer(lo=0)),
        "backbone_lr_scale": fatal(real(lo=0.0, hi=1.0, lo_open=True)),
    },
    TrainConfig: {
        "steps": harmless(_steps),
        "batch_size": fatal(integer(lo=1)),
        "grad_accum": harmless(integer(lo=1)),  # same gradient, less memory
        "seed": fatal(integer(lo=0)),
        "device": harmless(text(pattern=r"auto|cpu|cuda(:\d+)?|mps",
                                    describe="'auto', 'cpu', 'cuda', 'cuda:N' or 'mps'")),
        "bf16": harmless(boolean()),
        "log_every": harmless(_steps),
        "ckpt_every": harmless(_cadence),
        "keep_last": harmless(_cadence),
        "out_dir": harmless(text()),
        "eval_every": harmless(_cadence),
        "resume": harmless(boolean()),
        "used_out_dir": harmless(choice(*USED_OUT_DIR_POLICIES)),
        "nonfinite": harmless(choice(*NONFINITE_POLICIES)),
        "max_nonfinite_skips": harmless(integer(lo=1)),
        # fatal although the maths is the same: the checkpoint layouts differ (one .pt file vs a sharded .dcp
        # folder) and a run is not converted from one to the other, so a change is refused instead of restarting
        "parallel": fatal(choice(*PARALLEL_MODES)),
    },
    DataConfig: {
        "image_size": fatal(integer(lo=8)),
        "augment": fatal(choice(*AUGMENT_MODES)),
        "augment_variants": fatal(integer(lo=1)),
        "augment_p": fatal(real(lo=0.0, hi=1.0)),
        "augment_recipe": fatal(choice(*AUGMENT_RECIPES)),
        "pad_zero_dims": fatal(integer(lo=0)),
        "normalizer": fatal(choice(*NORMALIZER_RULES, renamed=RENAMED_NORMALIZERS)),
        "state_norm_dims": fatal(optional(index_list())),
        "chat_template": fatal(boolean()),
        "render_reflections": fatal(boolean()),
        "encoder_dtype": fatal(choice(*ENCODER_DTYPES)),
    },
    EvalConfig: {  # how the policy is evaluated, not what it is: a resumed run may change them
        # defined with the envs they configure (nowwam.envs.protocol, nowwam.envs.liberoplus)
        "protocol": harmless(choice(*EVAL_PROTOCOLS, renamed=RENAMED_PROTOCOLS)),
        "liberoplus_task_string": harmless(choice(*TASK_STRINGS)),
        "chunk_execute": harmless(integer(lo=1)),
        "precision": harmless(choice(*PRECISIONS)),
        "render_size": harmless(optional(integer(lo=8))),
        "liberoplus_rollout": harmless(optional(choice(*ROLLOUTS))),
    },
    ExperimentConfig: {
        "model": fatal(instance_of(ModelConfig)),
        "loss": fatal(instance_of(LossConfig)),
        "optim": fatal(instance_of(OptimConfig)),
        "train": fatal(instance_of(TrainConfig)),
        "data": fatal(instance_of(DataConfig)),
        "eval": harmless(instance_of(EvalConfig)),
    },
}


def _rule_of(kind: type, name: str) -> FieldRule | None:
    for base in kind.__mro__:
        if base in FIELD_RULES:
            return FIELD_RULES[base].get(name)
    return None


def _section_name(kind: type) -> str:
    return next((_SECTIONS[b] for b in kind.__mro__ if b in _SECTIONS), kind.__name__)


def _flatten(d: dict[str, Any]) -> dict[str, Any]:
    return {f"{sec}.{k}": v for sec, values in d.items() for k, v in values.items()}


def _normalise(v: Any) -> Any:
    return [_normalise(x) for x in v] if isinstance(v, (list, tuple)) else v


def config_diff(old: dict[str, Any], new: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """``{"section.field": (old, new)}`` for every field whose value differs (two ``to_dict()`` outputs).

    A field missing on one side (an older config) is compared to the class default.

    Examples:
        >>> a, b = ExperimentConfig(), ExperimentConfig()
        >>> b.model.head, b.train.steps = "flow", 5
        >>> config_diff(a.to_dict(), b.to_dict())
        {'model.head': ('regression', 'flow'), 'train.steps': (1000, 5)}
    """
    defaults = _flatten(ExperimentConfig().to_dict())
    a, b = _flatten(old), _flatten(new)
    out = {}
    for key in sorted(set(a) | set(b), key=lambda k: (list(defaults).index(k) if k in defaults else 10**6, k)):
        va, vb = a.get(key, defaults.get(key)), b.get(key, defaults.get(key))
        # a value stored under an option's old name (a run folder of an older version) is the same value
        if _normalise(canonical_value(key, va)) != _normalise(canonical_value(key, vb)):
            out[key] = (va, vb)
    return out


def canonical_value(key: str, value: Any) -> Any:
    """``value`` of ``"section.field"`` under its current name: a renamed option's old name maps to the new one.

    For comparing a stored config (a run folder, a policy bundle) with a requested one; quiet (no warning).

    Examples:
        >>> canonical_value("data.normalizer", "authors"), canonical_value("data.normalizer", "zscore")
        ('minmax_clamped', 'zscore')
    """
    rule = _field_rule(key)
    return rule.canonical(value) if rule is not None else value


def _field_rule(key: str) -> FieldRule | None:
    section, _, name = key.partition(".")
    kind = next((k for k, s in _SECTIONS.items() if s == section), None)
    return _rule_of(kind, name) if kind is not None else None


def field_options(key: str) -> tuple[str, ...]:
    """The allowed values of a fixed-choice field ``"section.field"``, e.g. for a CLI's ``choices``.

    Examples:
        >>> field_options("data.augment")
        ('none', 'online', 'cached')
        >>> field_options("train.steps")
        Traceback (most recent call last):
        ...
        ValueError: train.steps is not a field with a fixed set of values
    """
    rule = _field_rule(key)
    if rule is None or rule.check_value.options is None:
        raise ValueError(f"{key} is not a field with a fixed set of values")
    return rule.check_value.options


def resume_class(key: str) -> str:
    """``"fatal"`` or ``"harmless"`` for ``"section.field"`` (unknown fields count as fatal)."""
    rule = _field_rule(key)
    return rule.on_resume if rule is not None else FATAL


def resume_conflicts(stored: dict[str, Any], requested: dict[str, Any]) -> tuple[list[str], list[str]]:
    """Split the differences between a run folder's config and a requested one.

    Returns ``(fatal, harmless)`` lists of ``"section.field: stored -> requested"`` lines.

    Examples:
        >>> a, b = ExperimentConfig(), ExperimentConfig()
        >>> b.loss.lambda_vis, b.train.steps = 0.0, 5
        >>> resume_conflicts(a.to_dict(), b.to_dict())
        (['loss.lambda_vis: 0.5 -> 0.0'], ['train.steps: 1000 -> 5'])
    """
    fatal_lines, harmless_lines = [], []
    for key, (old, new) in config_diff(stored, requested).items():
        line = f"{key}: {old!r} -> {new!r}"
        (harmless_lines if resume_class(key) == HARMLESS else fatal_lines).append(line)
    return fatal_lines, harmless_lines


def _admits_none(field: dataclasses.Field) -> bool:
    kind = field.type if isinstance(field.type, str) else repr(field.type)
    return "None" in kind or "Optional" in kind or kind == "Any"


def _parse(value: str, current: Any, name: str, field: dataclasses.Field | None = None) -> Any:
    if value.lower() in ("none", "null") and (field is None or _admits_none(field)):
        return None  # a field that cannot be None keeps the word: data.augment=none is the mode "none"
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value  # a bare string
    if isinstance(current, bool) and not isinstance(parsed, bool):
        raise ValueError(f"override {name}={value!r}: expected true/false")
    if isinstance(current, tuple) and isinstance(parsed, list):
        parsed = tuple(parsed)
    if isinstance(current, float) and isinstance(parsed, int) and not isinstance(parsed, bool):
        parsed = float(parsed)
    return parsed


def apply_overrides(cfg: ExperimentConfig, overrides: Sequence[str]) -> ExperimentConfig:
    """Apply ``["train.steps=100", "model.backbone=zimage", ...]`` in place.

    Examples:
        >>> cfg = apply_overrides(ExperimentConfig(), ["train.steps=5", "model.backbone=zimage", "optim.lr=3e-4"])
        >>> cfg.train.steps, cfg.model.backbone, cfg.optim.lr
        (5, 'zimage', 0.0003)
        >>> apply_overrides(cfg, ["data.augment=none"]).data.augment  # a mode named "none", not None
        'none'
        >>> apply_overrides(cfg, ["train.stepz=1"])  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: unknown config field 'train.stepz'; train has: steps, batch_size, ...
        >>> apply_overrides(cfg, ["optim.grad_clip=-1"])
        Traceback (most recent call last):
        ...
        nowwam.training.config_rules.ConfigError: override 'optim.grad_clip=-1': optim.grad_clip=-1.0: expected a finite number > 0
    """
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like section.field=value")
        path, value = item.split("=", 1)
        parts = path.strip().lstrip("-").split(".")
        if len(parts) != 2 or not hasattr(cfg, parts[0]):
            raise ValueError(f"override {item!r}: expected one of model.*, loss.*, optim.*, train.*, data.*, eval.*")
        section = getattr(cfg, parts[0])
        fields = {f.name: f for f in dataclasses.fields(section)}
        if parts[1] not in fields:
            raise ValueError(f"unknown config field {path!r}; {parts[0]} has: {', '.join(fields)}")
        try:
            setattr(section, parts[1], _parse(value, getattr(section, parts[1]), path, fields[parts[1]]))
        except ConfigError as err:
            raise ConfigError(f"override {item!r}: {err}") from None
    return cfg.check()


def _cpu_default() -> ExperimentConfig:
    cfg = ExperimentConfig()
    cfg.optim = OptimConfig(lr=1e-3, warmup_steps=50, ema_decay=0.99)
    cfg.train = TrainConfig(steps=600, batch_size=16, ckpt_every=200, device="cpu")
    # 64 px cameras rendered without reflections (identically for demos and evaluation). The authors'
    # augmentation, as 4 cached variants per frame: on the tutorial's 24 demonstrations it lifted a
    # random-weights run from 7/20 to 13/20 held-out episodes (docs/ablation.md), for ~3 min of encoding
    # through the shipped pocket VAE.
    cfg.data = DataConfig(image_size=64, render_reflections=False, augment="cached")
    return cfg


def _libero_authors() -> ExperimentConfig:
    # The NowWAM paper and its authors' public LIBERO config (github.com/xmz111/NowWAM): klein-4B pruned
    # to 5+10 blocks, expert width 1024, regression head, AdamW 1e-4 constant after 2,110 warm-up steps,
    # 42,210 steps, batch 64, wd 0, clip 1.0, bf16, EMA 0.9999 every step. Every value below is one row
    # of docs/recipe.md (nowwam/training/recipe.py holds the table and checks this preset against it).
    return ExperimentConfig(
        model=ModelConfig(backbone="flux2", pretrained="black-forest-labs/FLUX.2-klein-base-4B", keep_double=5,
                          keep_single=10, expert_width=1024, head="regression", expert_style="mirrored",
                          expert_init="backbone", expert_init_seed=1234, rope_slots="edit_reference"),
        loss=LossConfig(),
        optim=OptimConfig(lr=1e-4, warmup_steps=2110, schedule="constant", grad_clip=1.0, ema_decay=0.9999,
                          betas=(0.9, 0.95), warmup_offset=0),
        train=TrainConfig(steps=42210, batch_size=64, ckpt_every=2000, out_dir="outputs/libero_authors"),
        data=DataConfig(image_size=224, augment="online", normalizer="minmax_clamped", chat_template=True,
                        render_reflections=True, encoder_dtype="bf16"),
        # scored the authors' way: their rollout (long: 30 settle steps, 400 / 700 steps, the stored init state on
        # LIBERO-Plus), bf16 with an fp32 residual stream and softmax, the LIBERO-Plus instruction verbatim
        eval=EvalConfig(protocol="long", liberoplus_rollout="stored_state", liberoplus_task_string="verbatim",
                        precision="bf16_fp32_residual"),
    )


#: the authors' RoboCasa state dims that are z-scored (their public RoboCasa config); the others pass unchanged
ROBOCASA_AUTHORS_STATE_DIMS = [0, 1, 2, 9, 10, 11]


def _robocasa_authors() -> ExperimentConfig:
    # The authors' public RoboCasa GR1 config (github.com/xmz111/NowWAM): backbone NOT pruned (klein-4B: 5 double + 20 single);
    # flow head, 4 Euler steps, shift 5, flow loss weighted by their bell over the shifted sigma
    # (training/_core/models/backbones/schedulers/scheduler_continuous.py); z-score clipped to [-5, 5]
    # (training/robocasa_data.py) normalisation (state only on dims 0, 1, 2, 9, 10, 11); all 16 steps of a chunk executed; one ego-view
    # camera at 224 x 224. Action / state layout: the authors' 47-dim action (2 x 9 wrist pose + 29 joints)
    # and 76-dim state -- what their data holds; a run on this env's 29-dim joint data sets
    # model.action_dim=29 model.state_dim=29 (docs/envs.md, RoboCasa).
    cfg = _libero_authors()
    cfg.model.keep_double, cfg.model.keep_single = 5, 20
    cfg.model.head, cfg.model.flow_steps, cfg.model.flow_shift = "flow", 4, 5.0
    cfg.model.flow_loss_weighting = "bell"
    cfg.model.action_dim, cfg.model.state_dim = 47, 76
    cfg.data.normalizer, cfg.data.state_norm_dims = "zscore_clamped", list(ROBOCASA_AUTHORS_STATE_DIMS)
    cfg.data.image_size = 224
    # training/robocasa_data.py augment_image: always a 95 % crop squashed to 224, stronger jitter, no noise / rotation
    cfg.data.augment_recipe = "robocasa"
    cfg.data.pad_zero_dims = 6  # robocasa_data.action_chunk: chunk[padding, :6] = 0 after normalising
    cfg.eval.chunk_execute = cfg.model.chunk_size  # all 16 steps executed, no replanning mid-chunk
    cfg.eval.protocol = "long"
    cfg.train.out_dir = "outputs/robocasa_authors"
    return cfg


def _zimage_authors() -> ExperimentConfig:
    cfg = _libero_authors()
    # pretrained=None on purpose: point model.pretrained at your local Z-Image-6B diffusers folder
    # the authors' public Z-Image inference code (nowwam/zimage.py): Z-Image-style expert blocks at width 1280
    # (30 x 128 heads), image at raw_cap_len + 1, actions at the end of the RoPE table (rope_slots="table_end")
    cfg.model = ModelConfig(backbone="zimage", pretrained=None, expert_width=1280, expert_style="zimage", rope_slots="table_end")
    cfg.train.out_dir = "outputs/libero_zimage"
    return cfg


#: Shipped configurations: the small CPU default and the authors' setups.
PRESETS = {
    "cpu_default": _cpu_default,
    "libero_authors": _libero_authors,
    "libero_zimage_authors": _zimage_authors,
    "robocasa_authors": _robocasa_authors,
}
