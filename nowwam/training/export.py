"""The shareable policy folder: config JSON + ``model.safetensors`` + normaliser statistics, no pickle.

Like a diffusers or LeRobot model folder::

    policy/
      config.json          # experiment config, encoder spec, recipe fields, format version
      model.safetensors    # the NowWAM weights (EMA when training used it)
      normalizer.json      # min/max statistics and the normaliser rules

:meth:`NowWAMPolicy.from_pretrained` rebuilds a ready TorchRL actor
(images + instruction + state -> action chunk) from it in one call; the
frozen VAE and text encoder are rebuilt from the folders / hub ids named in
the encoder spec (or as the seeded tiny ones).
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictSequential

from nowwam.training.bundle import EncoderSpec, bundle_recipe
from nowwam.training.config import ExperimentConfig

__all__ = ["NowWAMPolicy", "export_policy", "POLICY_FORMAT"]

POLICY_FORMAT = "nowwam-policy"
_VERSION = 1


def _normalizer_json(normalizer) -> dict[str, Any] | None:
    if normalizer is None:
        return None
    st = normalizer.get_extra_state()
    return {**st, "low": [t.tolist() for t in st["low"]], "high": [t.tolist() for t in st["high"]]}


def export_policy(
    out_dir: str | os.PathLike,
    model: torch.nn.Module,
    cfg: ExperimentConfig,
    encoders: EncoderSpec,
    normalizer=None,
    *,
    gripper: dict[str, Any] | str | None = None,
) -> Path:
    """Write ``model`` (pass the EMA copy) with its config, recipe and normaliser to ``out_dir``.

    ``gripper`` is the training data's ``{"convention", "index"}``
    (``FrameDataset.info["gripper"]``) or just the convention's name; the loaded
    policy then maps and binarises its gripper command to the simulator's ±1.

    Files are written next to their final names and renamed, so an
    interrupted export never leaves a half-written file under a final name.
    """
    from safetensors.torch import save_file

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    if isinstance(gripper, str):
        gripper = {"convention": gripper, "index": -1}
    convention = gripper.get("convention") if gripper else None
    meta = {"format": POLICY_FORMAT, "version": _VERSION, "config": cfg.to_dict(), "encoders": asdict(encoders),
            "recipe": bundle_recipe(cfg, encoders, convention)}
    if convention is not None:
        meta["gripper"] = {"convention": convention, "index": int(gripper.get("index", -1))}
    for name, write in (
        ("model.safetensors", lambda p: save_file(state, str(p), metadata={"format": "pt"})),
        ("normalizer.json", lambda p: p.write_text(json.dumps(_normalizer_json(normalizer), indent=2))),
        ("config.json", lambda p: p.write_text(json.dumps(meta, indent=2))),
    ):
        tmp = out / f".{name}.tmp"
        write(tmp)
        os.replace(tmp, out / name)
    return out


class NowWAMPolicy(TensorDictSequential):
    """A ready TorchRL policy: ``[image encoder, text encoder, NowWAMActor]`` with its recipe.

    Examples:
        >>> import tempfile
        >>> from nowwam.training.builders import build_model
        >>> from nowwam.training.config import ModelConfig
        >>> cfg = ExperimentConfig(model=ModelConfig(chunk_size=4))
        >>> spec = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3))
        >>> model = build_model(cfg.model, text_dim=48)
        >>> path = export_policy(tempfile.mkdtemp(), model, cfg, spec)
        >>> policy = NowWAMPolicy.from_pretrained(path)
        >>> sorted(p.name for p in path.iterdir())
        ['config.json', 'model.safetensors', 'normalizer.json']
        >>> policy.recipe["data.image_size"]
        32
    """

    recipe: dict[str, Any]
    config: ExperimentConfig
    encoders: EncoderSpec

    @classmethod
    def from_pretrained(
        cls,
        path: str | os.PathLike,
        *,
        expect: dict[str, Any] | None = None,
        seed: int = 0,
        device: torch.device | str | None = None,
    ) -> "NowWAMPolicy":
        """Load a folder written by :func:`export_policy`.

        Args:
            path: the policy folder.
            expect: recipe fields the caller will use (``{"data.image_size": 224}``;
                None values ignored); a difference from the stored value raises
                :class:`~nowwam.training.recipe.RecipeMismatchError`.
            seed: seed of the action head's noise generator.
            device: where to put the policy.
        """
        from safetensors.torch import load_file

        from nowwam.data import MinMaxNormalize
        from nowwam.modules.encoders import LatentEncoderModule, TextEncoderModule
        from nowwam.modules.policy import NowWAMActor
        from nowwam.training.builders import build_model
        from nowwam.training.recipe import check_recipe

        path = Path(path)
        cfg_path = path / "config.json"
        if not cfg_path.is_file():
            raise FileNotFoundError(f"{cfg_path} not found: is {path} a policy folder written by export_policy?")
        meta = json.loads(cfg_path.read_text())
        if meta.get("format") != POLICY_FORMAT:
            raise ValueError(f"{cfg_path}: format {meta.get('format')!r} is not {POLICY_FORMAT!r}")
        if int(meta.get("version", 0)) > _VERSION:
            raise ValueError(f"{cfg_path}: format version {meta['version']} is newer than this library's ({_VERSION})")
        for name in ("model.safetensors", "normalizer.json"):
            if not (path / name).is_file():
                raise FileNotFoundError(f"{path / name} is missing: the policy folder is incomplete")
        recipe = meta["recipe"]
        if expect:
            check_recipe(recipe, expect, where=f"policy in {path}")
        cfg = ExperimentConfig.from_dict(meta["config"])
        enc = dict(meta["encoders"])
        enc["text_hidden_layers"] = tuple(enc["text_hidden_layers"])
        spec = EncoderSpec(**enc)
        image, text = spec.build()
        model = build_model(cfg.model, text_dim=text.embed_dim if cfg.model.pretrained is None else None)
        weights = load_file(str(path / "model.safetensors"))
        missing, unexpected = model.load_state_dict(weights, strict=False)
        if missing or unexpected:
            raise ValueError(f"{path / 'model.safetensors'} does not fit the config: missing {missing[:5]}, "
                             f"unexpected {unexpected[:5]}")
        normalizer = None
        stats = json.loads((path / "normalizer.json").read_text())
        if stats is not None:
            normalizer = MinMaxNormalize()
            normalizer.set_extra_state({**stats, "low": [torch.tensor(v) for v in stats["low"]],
                                        "high": [torch.tensor(v) for v in stats["high"]]})
        model.eval()
        actor = NowWAMActor(model, normalizer=normalizer, generator=torch.Generator().manual_seed(seed))
        modules = [LatentEncoderModule(image, size=spec.image_size), TextEncoderModule(text), actor]
        if meta.get("gripper"):  # the simulator gets exactly -1 / +1 whatever the training data's convention
            from nowwam.data.gripper import GripperToEnv

            modules.append(GripperToEnv(meta["gripper"]["convention"], gripper_index=meta["gripper"]["index"]))
        policy = cls(*modules)
        if device is not None:
            policy = policy.to(device)
        policy.recipe, policy.config, policy.encoders = recipe, cfg, spec
        return policy
