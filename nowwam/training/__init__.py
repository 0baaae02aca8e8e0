"""Training: typed configs, a replaceable trainer, crash-safe checkpoints."""
from nowwam.training.builders import build_loss, build_model
from nowwam.training.checkpoint import (
    CheckpointError,
    atomic_save,
    latest_checkpoint,
    latest_valid_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from nowwam.training.config import (
    PRESETS,
    ExperimentConfig,
    LossConfig,
    ModelConfig,
    OptimConfig,
    TrainConfig,
    ConfigError,
    apply_overrides,
)
from nowwam.training.metrics_log import MetricsSink
from nowwam.training.run_dir import RunFolderInUseError
from nowwam.training.sampler import EpochShuffleSampler
from nowwam.training.trainer import NonFiniteError, ResumeConfigError, Trainer, lr_lambda

__all__ = [
    "PRESETS",
    "CheckpointError",
    "ConfigError",
    "NonFiniteError",
    "ResumeConfigError",
    "RunFolderInUseError",
    "EpochShuffleSampler",
    "ExperimentConfig",
    "LossConfig",
    "MetricsSink",
    "ModelConfig",
    "OptimConfig",
    "TrainConfig",
    "Trainer",
    "apply_overrides",
    "atomic_save",
    "build_loss",
    "build_model",
    "latest_checkpoint",
    "latest_valid_checkpoint",
    "load_checkpoint",
    "lr_lambda",
    "save_checkpoint",
]
