"""Typed training configs with ``section.field=value`` command-line overrides."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any, Sequence

__all__ = [
    "ModelConfig",
    "LossConfig",
    "OptimConfig",
    "TrainConfig",
    "DataConfig",
    "EvalConfig",
    "ExperimentConfig",
    "apply_overrides",
    "PRESETS",
]


@dataclass
class ModelConfig:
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
    action_dim: int = 7
    chunk_size: int = 16
    state_dim: int = 8
    gradient_checkpointing: bool = False
    expert_style: str = "generic"  #: "generic" | "mirrored" (authors: FLUX.2 block types 1:1)
    expert_init: str = "random"  #: "random" | "backbone" (authors: resized from the backbone's weights)
    rope_slots: str = "sequence"  #: "sequence" | "authors" (FLUX.2: image at T=10, action k at (2, k, 0, 0))


@dataclass
class LossConfig:
    """Options of :class:`~nowwam.objectives.NowWAMLoss`."""

    visual_target: str = "current"
    target_offset: int | None = None
    sigma_sampling: str = "shifted"
    shift: float = 0.25
    visual_loss: bool = True
    lambda_vis: float = 0.5
    lambda_act: float = 1.0


@dataclass
class OptimConfig:
    lr: float = 1e-4
    weight_decay: float = 0.0
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 0
    schedule: str = "constant"  #: "constant" | "cosine" (after warm-up)
    min_lr_ratio: float = 0.0  #: cosine floor as a fraction of lr
    grad_clip: float = 1.0
    ema_decay: float | None = 0.9999  #: None disables EMA
    warmup_offset: int = 1  #: warm-up factor (step + offset) / warmup_steps (authors: 0, i.e. step / 2110)


@dataclass
class TrainConfig:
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


@dataclass
class DataConfig:
    """What the policy's inputs look like: images, prompt, normalisation (stored in the policy bundle)."""

    image_size: int = 224  #: side of each camera fed to the VAE
    augment: str = "none"  #: "none" | "online" (augment + encode every batch) | "cached" (K variants per frame)
    augment_variants: int = 4  #: K of augment="cached"
    augment_p: float = 0.65  #: per-sample augmentation probability
    normalizer: str = "minmax"  #: "minmax" (constant dim -> 0, no clamp) | "authors" (clamp [-5, 5], range < 1e-4 -> x - min)
    chat_template: bool = False  #: wrap prompts in the Qwen chat template (one user message, generation prompt, no thinking)
    render_reflections: bool = True  #: MuJoCo render flags the training frames were rendered with


@dataclass
class EvalConfig:
    """How a policy is evaluated (recorded with the results)."""

    protocol: str = "standard"  #: "standard" (10 settle; 220/280/300/520) | "authors" (30 settle; 400, 700 for libero_10)
    liberoplus_task_string: str = "stripped"  #: "stripped" (file-name suffix removed) | "verbatim" (as the authors passed it)
    chunk_execute: int = 12  #: actions executed per 16-step chunk


@dataclass
class ExperimentConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ExperimentConfig":
        """Inverse of :meth:`to_dict` (unknown fields raise ``TypeError``)."""
        sections = {"model": ModelConfig, "loss": LossConfig, "optim": OptimConfig, "train": TrainConfig,
                    "data": DataConfig, "eval": EvalConfig}
        out = {}
        for name, kind in sections.items():
            values = dict(d.get(name, {}))
            if "betas" in values:
                values["betas"] = tuple(values["betas"])
            out[name] = kind(**values)
        return cls(**out)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


def _parse(value: str, current: Any, name: str) -> Any:
    if value.lower() in ("none", "null"):
        return None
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
        >>> apply_overrides(cfg, ["train.stepz=1"])
        Traceback (most recent call last):
        ...
        ValueError: unknown config field 'train.stepz'; train has: steps, batch_size, grad_accum, seed, device, bf16, log_every, ckpt_every, keep_last, out_dir, eval_every, resume
    """
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like section.field=value")
        path, value = item.split("=", 1)
        parts = path.strip().lstrip("-").split(".")
        if len(parts) != 2 or not hasattr(cfg, parts[0]):
            raise ValueError(f"override {item!r}: expected one of model.*, loss.*, optim.*, train.*, data.*, eval.*")
        section = getattr(cfg, parts[0])
        names = [f.name for f in dataclasses.fields(section)]
        if parts[1] not in names:
            raise ValueError(f"unknown config field {path!r}; {parts[0]} has: {', '.join(names)}")
        setattr(section, parts[1], _parse(value, getattr(section, parts[1]), path))
    return cfg


def _cpu_default() -> ExperimentConfig:
    cfg = ExperimentConfig()
    cfg.optim = OptimConfig(lr=1e-3, warmup_steps=50, ema_decay=0.99)
    cfg.train = TrainConfig(steps=600, batch_size=16, ckpt_every=200, device="cpu")
    # 64 px cameras rendered without reflections (identically for demos and evaluation)
    cfg.data = DataConfig(image_size=64, render_reflections=False)
    return cfg


def _libero_authors() -> ExperimentConfig:
    # FACTS.md: klein-4B pruned to 5+10 blocks, expert width 1024, regression head,
    # AdamW 1e-4 constant after 2,110 warm-up steps, 42,210 steps, batch 64, wd 0,
    # clip 1.0, bf16, EMA 0.9999 every step.
    # FACTS.md "Authors' recipe, detail by detail": every value below is one row of docs/recipe.md
    # (nowwam/training/recipe.py holds the table and checks this preset against it).
    return ExperimentConfig(
        model=ModelConfig(backbone="flux2", pretrained="black-forest-labs/FLUX.2-klein-base-4B", keep_double=5,
                          keep_single=10, expert_width=1024, head="regression", expert_style="mirrored",
                          expert_init="backbone", rope_slots="authors"),
        loss=LossConfig(),
        optim=OptimConfig(lr=1e-4, warmup_steps=2110, schedule="constant", grad_clip=1.0, ema_decay=0.9999,
                          betas=(0.9, 0.95), warmup_offset=0),
        train=TrainConfig(steps=42210, batch_size=64, ckpt_every=2000, out_dir="outputs/libero_authors"),
        data=DataConfig(image_size=224, augment="online", normalizer="authors", chat_template=True,
                        render_reflections=True),
        eval=EvalConfig(protocol="authors", liberoplus_task_string="verbatim"),
    )


def _robocasa_authors() -> ExperimentConfig:
    # FACTS.md: RoboCasa GR1 uses flow matching on 29-dim joint actions, 4 Euler steps, shift 5.
    cfg = _libero_authors()
    cfg.model.head, cfg.model.flow_steps, cfg.model.flow_shift = "flow", 4, 5.0
    cfg.model.action_dim = 29
    cfg.train.out_dir = "outputs/robocasa_authors"
    return cfg


def _zimage_authors() -> ExperimentConfig:
    cfg = _libero_authors()
    # pretrained=None on purpose: point model.pretrained at your local Z-Image-6B diffusers folder
    # FACTS.md documents only the Z-Image expert's width (1280, 30 x 128 heads): the generic style;
    # RoPE slots and the mirrored style are FLUX.2-only
    cfg.model = ModelConfig(backbone="zimage", pretrained=None, expert_width=1280)
    cfg.train.out_dir = "outputs/libero_zimage"
    return cfg


#: Shipped configurations: the small CPU default and the authors' setups.
PRESETS = {
    "cpu_default": _cpu_default,
    "libero_authors": _libero_authors,
    "libero_zimage_authors": _zimage_authors,
    "robocasa_authors": _robocasa_authors,
}
