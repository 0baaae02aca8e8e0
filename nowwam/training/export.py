"""Export a trained model as a policy folder (thin wrappers onto :mod:`nowwam.policy_folder`).

There is one policy format (:class:`~nowwam.policy_folder.NowWAMPolicy`:
``config.json`` + ``model.safetensors`` + ``normalizer.json`` + ``README.md``,
frozen parts in the folder or by hub id, on huggingface_hub's
``save_pretrained`` / ``from_pretrained`` / ``push_to_hub`` conventions).
:func:`export_policy` is the training side's one-call writer; ``NowWAMPolicy``
is re-exported here for code written against this module.

A loaded ``NowWAMPolicy`` is not deterministic by default: its LIBERO (regression) head maps
noise drawn at every call to the chunk, so one observation gives different actions call to call
(a fresh load repeats the same *sequence*). ``nowwam.modules.policy.set_noise_seed(policy, 0)``
switches it to a fixed noise per call (same observation, same chunk); ``None`` switches back.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from nowwam.policy_folder import POLICY_FORMAT, EncoderSpec, NowWAMPolicy
from nowwam.training.config import ExperimentConfig

__all__ = ["NowWAMPolicy", "export_policy", "POLICY_FORMAT"]


def export_policy(
    out_dir: str | os.PathLike,
    model: torch.nn.Module,
    cfg: ExperimentConfig,
    encoders: EncoderSpec,
    normalizer=None,
    *,
    gripper: dict[str, Any] | str | None = None,
    trained_on: dict[str, Any] | str | None = None,
    eval_table: str | None = None,
) -> Path:
    """Write ``model`` (pass the EMA copy) with its config, recipe and normaliser as a policy folder at ``out_dir``.

    ``gripper`` is the training data's ``{"convention", "index"}``
    (``FrameDataset.info["gripper"]``) or just the convention's name; the loaded
    policy then maps and binarises its gripper command to the simulator's ±1.
    ``trained_on`` / ``eval_table`` go into the model card (``README.md``).
    Every file is written atomically (:func:`nowwam.safe_write.atomic_write`).

    Examples:
        >>> import tempfile
        >>> from nowwam.training.builders import build_model
        >>> from nowwam.training.config import EvalConfig, ModelConfig
        >>> cfg = ExperimentConfig(model=ModelConfig(chunk_size=4), eval=EvalConfig(chunk_execute=4))
        >>> spec = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3))
        >>> path = export_policy(tempfile.mkdtemp(), build_model(cfg.model, text_dim=48), cfg, spec)
        >>> sorted(p.name for p in path.iterdir())
        ['README.md', 'config.json', 'model.safetensors', 'normalizer.json']
        >>> NowWAMPolicy.from_pretrained(path).recipe["data.image_size"]
        32
    """
    card = {k: v for k, v in {"trained_on": trained_on, "eval_table": eval_table}.items() if v is not None}
    policy = NowWAMPolicy.from_parts(model, cfg.to_dict(), encoders, normalizer, gripper=gripper, card=card)
    out = Path(out_dir)
    policy.save_pretrained(out)
    return out
