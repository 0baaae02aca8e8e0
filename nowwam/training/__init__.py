"""Training: typed configs, a replaceable trainer, crash-safe checkpoints."""
from nowwam.training.builders import build_loss, build_model
from nowwam.training.checkpoint import atomic_save, latest_checkpoint, load_checkpoint, save_checkpoint
from nowwam.training.config import (
    PRESETS,
    ExperimentConfig,
    LossConfig,
    ModelConfig,
    OptimConfig,
    TrainConfig,
    apply_overrides,
)
from nowwam.training.sampler import EpochShuffleSampler
from nowwam.training.trainer import Trainer, lr_lambda

__all__ = [
    "PRESETS",
    "EpochShuffleSampler",
    "ExperimentConfig",
    "LossConfig",
    "ModelConfig",
    "OptimConfig",
    "TrainConfig",
    "Trainer",
    "apply_overrides",
    "atomic_save",
    "build_loss",
    "build_model",
    "latest_checkpoint",
    "load_checkpoint",
    "lr_lambda",
    "save_checkpoint",
]
