"""A trained policy on disk: config + encoder spec + checkpoint -> TorchRL policy.

``train_libero.py`` writes ``policy.json`` next to its checkpoints; evaluation
scripts (and worker processes, which need a picklable factory) rebuild the
exact policy from it, EMA weights and training normaliser included.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from nowwam.training.checkpoint import latest_checkpoint, load_checkpoint
from nowwam.training.config import ExperimentConfig, config_diff

__all__ = ["EncoderSpec", "write_policy_bundle", "load_policy_bundle", "read_gripper_convention", "bundle_recipe"]


@dataclass
class EncoderSpec:
    """How to rebuild the image and text encoders a policy was trained with.

    ``vae`` / ``text_encoder`` are diffusers / transformers folders (or hub ids);
    None means the seeded tiny random encoder with ``tiny_text`` options.
    """

    backbone: str = "flux2"
    image_size: int = 224
    vae: str | None = None
    text_encoder: str | None = None
    text_hidden_layers: tuple[int, ...] = (9, 18, 27)
    tiny_text: dict[str, Any] = field(default_factory=dict)
    #: context length of a pretrained ``text_encoder`` (None: the encoder's default, 128)
    text_max_length: int | None = None
    use_chat_template: bool = False  #: Qwen chat template around the prompt (the authors': on)

    def build(self):
        from nowwam.modules.encoders import Flux2LatentEncoder, Qwen3TextEncoder, ZImageLatentEncoder

        image_cls = Flux2LatentEncoder if self.backbone == "flux2" else ZImageLatentEncoder
        image = image_cls.from_pretrained(self.vae) if self.vae else image_cls.tiny()
        layers = tuple(self.text_hidden_layers)
        chat = {"use_chat_template": bool(self.use_chat_template)}
        if self.text_encoder:
            length = {} if self.text_max_length is None else {"max_length": int(self.text_max_length)}
            text = Qwen3TextEncoder.from_pretrained(self.text_encoder, hidden_layers=layers, **length, **chat)
        else:
            text = Qwen3TextEncoder.tiny(hidden_layers=layers, **self.tiny_text, **chat)
        return image, text


def bundle_recipe(cfg: ExperimentConfig, encoders: EncoderSpec, gripper: str | None = None) -> dict[str, Any]:
    """The recipe fields a trained policy expects (:data:`~nowwam.training.recipe.POLICY_FIELDS`).

    The encoder spec's image size and chat template are what the policy was
    trained with; ``gripper`` is the dataset's gripper convention, if known.
    """
    from nowwam.training.recipe import POLICY_FIELDS, resolve

    out = {f: resolve(cfg, f) for f in POLICY_FIELDS}
    out["data.image_size"] = encoders.image_size
    out["data.chat_template"] = bool(encoders.use_chat_template)
    out["data.gripper"] = gripper
    return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def write_policy_bundle(run_dir: str | os.PathLike, cfg: ExperimentConfig, encoders: EncoderSpec,
                        gripper: dict[str, Any] | str | None = None) -> Path:
    """Write ``policy.json``: the config, the encoder spec and the recipe fields a policy expects.

    ``gripper`` is the training data's ``{"convention", "index"}``
    (``FrameDataset.info["gripper"]``), applied before ``env.step`` by :func:`load_policy_bundle`.
    """
    path = Path(run_dir) / "policy.json"
    if isinstance(gripper, str):  # just the convention's name: the gripper is the last action dim
        gripper = {"convention": gripper, "index": -1}
    convention = gripper.get("convention") if gripper else None
    meta = {"config": cfg.to_dict(), "encoders": asdict(encoders), "recipe": bundle_recipe(cfg, encoders, convention)}
    if gripper is not None:
        meta["gripper"] = {"convention": convention, "index": int(gripper.get("index", -1))}
    path.write_text(json.dumps(meta, indent=2))
    return path


def read_gripper_convention(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """The ``{"convention", "index"}`` a run's ``policy.json`` records (``None`` for runs without one)."""
    path = Path(run_dir) / "policy.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: is {run_dir} a training run folder (train_libero.py --out)?")
    gripper = json.loads(path.read_text()).get("gripper")
    if gripper is not None and gripper.get("convention") is not None:
        from nowwam.data.gripper import check_gripper_convention

        check_gripper_convention(gripper["convention"])
        return gripper
    return None


def load_policy_bundle(
    run_dir: str | os.PathLike,
    *,
    checkpoint: str | os.PathLike | None = None,
    use_ema: bool = True,
    seed: int = 0,
    expect: dict[str, Any] | None = None,
):
    """Rebuild ``(policy, info)`` from a training run folder.

    The policy is ``images + instruction + state -> ("vla_action", "chunk")``
    (encoders chained before a :class:`~nowwam.modules.policy.NowWAMActor`),
    with the checkpoint's normaliser. ``info`` holds the config, the encoder
    spec, the recipe fields and the checkpoint path.

    ``expect`` (``{"data.image_size": 224, ...}``, None values ignored) is
    checked against the stored recipe: a difference raises
    :class:`~nowwam.training.recipe.RecipeMismatchError` naming the fields.
    """
    from nowwam.data import MinMaxNormalize
    from nowwam.modules.encoders import LatentEncoderModule, TextEncoderModule
    from nowwam.modules.policy import NowWAMActor, make_nowwam_policy
    from nowwam.training.builders import build_model

    run_dir = Path(run_dir)
    meta_path = run_dir / "policy.json"
    if not meta_path.exists():
        raise FileNotFoundError(f"{meta_path} not found: is {run_dir} a training run folder (train_libero.py --out)?")
    meta = json.loads(meta_path.read_text())
    cfg = ExperimentConfig.from_dict(meta["config"])
    recipe = meta.get("recipe")
    expect = {k: v for k, v in (expect or {}).items() if v is not None}
    if expect:
        from nowwam.training.recipe import check_recipe

        if recipe is None:
            raise ValueError(f"{meta_path} predates recipe fields; it cannot be checked against {sorted(expect)}")
        check_recipe(recipe, expect, where=f"policy in {run_dir}")
    spec = EncoderSpec(**{**meta["encoders"], "text_hidden_layers": tuple(meta["encoders"]["text_hidden_layers"])})
    ckpt_path = Path(checkpoint) if checkpoint else latest_checkpoint(run_dir / "checkpoints")
    if ckpt_path is None:
        raise FileNotFoundError(f"no checkpoint under {run_dir / 'checkpoints'}")
    state = load_checkpoint(ckpt_path)
    _check_checkpoint_matches(ckpt_path, state, meta["config"], meta_path)
    image, text = spec.build()
    model = build_model(cfg.model, text_dim=text.embed_dim if cfg.model.pretrained is None else None)
    if use_ema and state.get("ema") is not None:
        weights = {k[len("module."):]: v for k, v in state["ema"].items() if k.startswith("module.")}
    else:
        weights = {k[len("model."):]: v for k, v in state["loss"].items() if k.startswith("model.")}
    _load_weights(model, weights, ckpt_path)
    model.eval()
    normalizer = MinMaxNormalize()
    if "normalizer" in state.get("extra", {}):
        normalizer.load_state_dict(state["extra"]["normalizer"])
    else:
        normalizer = None
    actor = NowWAMActor(model, normalizer=normalizer, generator=torch.Generator().manual_seed(seed))
    policy = make_nowwam_policy(actor, LatentEncoderModule(image, size=spec.image_size), TextEncoderModule(text))
    gripper = read_gripper_convention(run_dir)
    if gripper is not None:  # the simulator gets exactly -1 / +1 whatever the training data's convention
        from nowwam.data.gripper import with_gripper_convention

        policy = with_gripper_convention(policy, gripper["convention"], gripper["index"])
    return policy, {"config": cfg, "encoders": spec, "checkpoint": ckpt_path, "gripper": gripper,
                    "recipe": recipe}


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


def _load_weights(model: torch.nn.Module, weights: dict[str, torch.Tensor], ckpt_path: Path, show: int = 5) -> None:
    """``load_state_dict`` with a short summary of what does not fit (not a dump of every tensor)."""
    own = model.state_dict()
    missing = [k for k in own if k not in weights]
    unexpected = [k for k in weights if k not in own]
    shapes = [f"{k}: {tuple(weights[k].shape)} in the checkpoint, {tuple(v.shape)} in the model"
              for k, v in own.items() if k in weights and tuple(weights[k].shape) != tuple(v.shape)]
    problems = []
    for what, items in (("missing", missing), ("unexpected", unexpected), ("of another shape", shapes)):
        if items:
            more = f" (+{len(items) - show} more)" if len(items) > show else ""
            problems.append(f"{len(items)} weight(s) {what}: {'; '.join(items[:show])}{more}")
    if problems:
        raise ValueError(f"the weights in {ckpt_path} do not fit the model built from the run's config:\n  "
                         + "\n  ".join(problems))
    model.load_state_dict(weights)
