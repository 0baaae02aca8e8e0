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
from nowwam.training.config import ExperimentConfig

__all__ = ["EncoderSpec", "write_policy_bundle", "load_policy_bundle", "bundle_recipe"]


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
    use_chat_template: bool = False  #: Qwen chat template around the prompt (the authors': on)

    def build(self):
        from nowwam.modules.encoders import Flux2LatentEncoder, Qwen3TextEncoder, ZImageLatentEncoder

        image_cls = Flux2LatentEncoder if self.backbone == "flux2" else ZImageLatentEncoder
        image = image_cls.from_pretrained(self.vae) if self.vae else image_cls.tiny()
        layers = tuple(self.text_hidden_layers)
        chat = {"use_chat_template": bool(self.use_chat_template)}
        if self.text_encoder:
            text = Qwen3TextEncoder.from_pretrained(self.text_encoder, hidden_layers=layers, **chat)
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
                        gripper: str | None = None) -> Path:
    path = Path(run_dir) / "policy.json"
    path.write_text(json.dumps({"config": cfg.to_dict(), "encoders": asdict(encoders),
                                "recipe": bundle_recipe(cfg, encoders, gripper)}, indent=2))
    return path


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
    image, text = spec.build()
    model = build_model(cfg.model, text_dim=text.embed_dim if cfg.model.pretrained is None else None)
    if use_ema and state.get("ema") is not None:
        weights = {k[len("module."):]: v for k, v in state["ema"].items() if k.startswith("module.")}
    else:
        weights = {k[len("model."):]: v for k, v in state["loss"].items() if k.startswith("model.")}
    model.load_state_dict(weights)
    model.eval()
    normalizer = MinMaxNormalize()
    if "normalizer" in state.get("extra", {}):
        normalizer.load_state_dict(state["extra"]["normalizer"])
    else:
        normalizer = None
    actor = NowWAMActor(model, normalizer=normalizer, generator=torch.Generator().manual_seed(seed))
    policy = make_nowwam_policy(actor, LatentEncoderModule(image, size=spec.image_size), TextEncoderModule(text))
    return policy, {"config": cfg, "encoders": spec, "checkpoint": ckpt_path, "recipe": recipe}
