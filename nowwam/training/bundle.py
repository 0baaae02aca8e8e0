"""A training run folder as a policy: ``policy.json`` + ``checkpoints/`` -> TorchRL policy.

``train_libero.py`` writes ``policy.json`` next to its checkpoints. It is the
same policy document a policy folder's ``config.json`` holds
(:mod:`nowwam.policy_folder.document`); only the weights come from a
checkpoint instead of ``model.safetensors``, and the one assembler
(:func:`~nowwam.policy_folder.assemble_policy`) builds the policy from
either. Evaluation scripts (and worker processes, which need a picklable
factory) rebuild the exact policy from it, EMA weights and training
normaliser included; ``policy.save_pretrained(folder)`` turns it into a
portable policy folder.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from nowwam.policy_folder import EncoderSpec, NowWAMPolicy, assemble_policy, read_document
from nowwam.policy_folder.document import normalize_gripper, policy_document
from nowwam.policy_folder.recipe import derive_recipe
from nowwam.safe_write import atomic_write
from nowwam.training.checkpoint import latest_checkpoint, load_checkpoint
from nowwam.training.config import ExperimentConfig, config_diff

__all__ = ["EncoderSpec", "write_policy_bundle", "load_policy_bundle", "read_gripper_convention", "bundle_recipe"]


def bundle_recipe(cfg: ExperimentConfig, encoders: EncoderSpec, gripper: str | None = None) -> dict[str, Any]:
    """The recipe fields a trained policy expects (:data:`~nowwam.policy_folder.POLICY_FIELDS`).

    The encoder spec's image size and chat template are what the policy was
    trained with; ``gripper`` is the dataset's gripper convention, if known.
    """
    return derive_recipe(cfg.to_dict(), encoders, gripper)


def write_policy_bundle(run_dir: str | os.PathLike, cfg: ExperimentConfig, encoders: EncoderSpec,
                        gripper: dict[str, Any] | str | None = None) -> Path:
    """Write ``policy.json``: the policy document of the run (config, encoder spec, gripper, recipe copy).

    ``gripper`` is the training data's ``{"convention", "index"}``
    (``FrameDataset.info["gripper"]``), applied before ``env.step`` by :func:`load_policy_bundle`.
    """
    path = Path(run_dir) / "policy.json"
    atomic_write(path, json.dumps(policy_document(cfg.to_dict(), encoders, gripper), indent=2))
    return path


def _document(run_dir: Path) -> tuple[Path, dict[str, Any]]:
    path = run_dir / "policy.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: is {run_dir} a training run folder (train_libero.py --out)?")
    return path, read_document(path, legacy_run=True)


def read_gripper_convention(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """The ``{"convention", "index"}`` a run's ``policy.json`` records (``None`` for runs without one)."""
    path = Path(run_dir) / "policy.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: is {run_dir} a training run folder (train_libero.py --out)?")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not JSON: {err}") from None
    return normalize_gripper(doc.get("gripper") if isinstance(doc, dict) else None, where=f"{path}: gripper")


def load_policy_bundle(
    run_dir: str | os.PathLike,
    *,
    checkpoint: str | os.PathLike | None = None,
    use_ema: bool = True,
    seed: int = 0,
    expect: dict[str, Any] | None = None,
):
    """Rebuild ``(policy, info)`` from a training run folder.

    The policy is a :class:`~nowwam.policy_folder.NowWAMPolicy`: ``images +
    instruction + state -> ("vla_action", "chunk")`` (encoders chained before a
    :class:`~nowwam.modules.policy.NowWAMActor`, then the gripper mapping), with
    the checkpoint's normaliser. ``info`` holds the config, the encoder spec, the
    recipe fields (derived from what is built) and the checkpoint path.

    ``expect`` (``{"data.image_size": 224, ...}``, None values ignored) is
    checked against the recipe: a difference raises
    :class:`~nowwam.policy_folder.RecipeMismatchError` naming the fields.
    """
    run_dir = Path(run_dir)
    meta_path, doc = _document(run_dir)
    cfg = ExperimentConfig.from_dict(doc["config"])
    ckpt_path = Path(checkpoint) if checkpoint else latest_checkpoint(run_dir / "checkpoints")
    if ckpt_path is None:
        raise FileNotFoundError(f"no checkpoint under {run_dir / 'checkpoints'}")
    state = load_checkpoint(ckpt_path)
    _check_checkpoint_matches(ckpt_path, state, doc["config"], meta_path)
    if use_ema and state.get("ema") is not None:
        weights = {k[len("module."):]: v for k, v in state["ema"].items() if k.startswith("module.")}
    else:
        weights = {k[len("model."):]: v for k, v in state["loss"].items() if k.startswith("model.")}
    normalizer = None
    if "normalizer" in state.get("extra", {}):
        from nowwam.data import BoundsNormalize

        normalizer = BoundsNormalize()
        try:
            normalizer.load_state_dict(state["extra"]["normalizer"])
        except (ValueError, KeyError, RuntimeError) as err:
            raise ValueError(f"{ckpt_path}: the stored normaliser is not valid: {err}") from None
    policy = assemble_policy(doc, weights, normalizer, cls=NowWAMPolicy, folder=None,
                             where=f"{ckpt_path} (for {meta_path})", seed=seed, expect=expect,
                             expect_where=f"policy in {run_dir}")
    return policy, {"config": cfg, "encoders": policy.encoders, "checkpoint": ckpt_path, "gripper": policy.gripper,
                    "recipe": policy.recipe}


def _check_checkpoint_matches(ckpt_path: Path, state: dict[str, Any], config: dict[str, Any], meta_path: Path) -> None:
    """Say what differs before trying to load weights into a model built from another config."""
    if not isinstance(state.get("loss"), dict):
        raise KeyError(f"{ckpt_path} holds no 'loss' weights (it has {sorted(state)}): not a checkpoint written "
                       "by nowwam's Trainer")
    stored = state.get("config")
    if isinstance(stored, dict):
        model_diff = {k: v for k, v in config_diff(stored, config).items() if k.startswith("model.")}
        if model_diff:
            lines = "\n  ".join(f"{k}: {a!r} (checkpoint) vs {b!r} ({meta_path.name})"
                                 for k, (a, b) in model_diff.items())
            raise ValueError(f"{ckpt_path} was trained with another model config than {meta_path}:\n  {lines}")
