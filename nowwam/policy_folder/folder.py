"""The policy folder, on huggingface_hub's conventions: ``save_pretrained`` / ``from_pretrained`` / ``push_to_hub``.

::

    policy/
      config.json          # the policy document (nowwam.policy_folder.document)
      model.safetensors    # the trained NowWAM weights (EMA when training used it), pruned backbone included
      normalizer.json      # the training statistics and normaliser rules
      README.md            # model card: what it was trained on, its recipe, its evaluation table
      vae/, text_encoder/, tokenizer/   # only for frozen parts that came from a local folder, not a hub id

The folder holds every file it needs or names a frozen part by hub id +
revision; it holds no local absolute path, so it loads the same after a move
to another machine. ``from_pretrained`` takes a folder or a hub id (resolved
with ``huggingface_hub.snapshot_download``, ``revision=`` as everywhere on the
hub); every write goes through :func:`nowwam.safe_write.atomic_write`.

A save is whole or absent: the folder is written beside the target and
swapped in complete (:mod:`nowwam.policy_folder.swap`), so a process killed
mid-save leaves the old policy or the new one, never new weights beside an
old normaliser. What is shared holds no path of the saving machine
(:mod:`nowwam.policy_folder.machine_paths`). A folder is read by the one link
rule of :mod:`nowwam.hub_cache`: its links may resolve inside the folder, or,
for a snapshot in the hub's cache, inside the hub cache root holding its repository
(``snapshots/<rev>/`` files are links into ``../../blobs/``). Relative and
absolute paths load alike, from any working directory.
"""
from __future__ import annotations

import json
import logging
import os
import tempfile
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch
from huggingface_hub import ModelCardData, ModelHubMixin
from tensordict.nn import TensorDictSequential

from nowwam.data.normalize import read_normalizer_json
from nowwam.hub_cache import check_links
from nowwam.modules.model import backbone_architecture
from nowwam.modules.policy import NowWAMActor
from nowwam.policy_folder.assemble import assemble_policy
from nowwam.policy_folder.document import policy_document, read_document
from nowwam.policy_folder.machine_paths import shareable_config, shareable_part_file
from nowwam.policy_folder.spec import EncoderSpec, is_hub_id, split_revision
from nowwam.policy_folder.swap import swapped_in_folder
from nowwam.safe_write import atomic_write

__all__ = ["NowWAMPolicy", "FOLDER_FILES", "PART_FOLDERS", "model_card", "store_frozen_parts", "update_model_card"]

logger = logging.getLogger(__name__)

#: the files every policy folder holds
FOLDER_FILES = ("config.json", "model.safetensors", "normalizer.json", "README.md")
#: the folders of frozen parts stored in a policy folder (pipeline layout)
PART_FOLDERS = ("vae", "text_encoder", "tokenizer")


class NowWAMPolicy(TensorDictSequential, ModelHubMixin, library_name="nowwam", tags=["robotics", "nowwam"]):
    """A ready TorchRL policy ``[image encoder, text encoder, NowWAMActor(, GripperToEnv)]`` and its recipe.

    Attributes set by the loaders: ``recipe`` (derived from the parts built,
    :func:`~nowwam.policy_folder.recipe.derive_recipe`), ``config`` (the
    experiment config as a dict), ``encoders`` (:class:`EncoderSpec`),
    ``gripper`` (``{"convention", "index"}`` or None) and ``card``.

    Examples:
        >>> import tempfile
        >>> from nowwam.modules import NowWAM
        >>> spec = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3))
        >>> model = NowWAM.from_config({"chunk_size": 4}, text_dim=48)
        >>> policy = NowWAMPolicy.from_parts(model, {"model": {"chunk_size": 4}}, spec)
        >>> folder = Path(tempfile.mkdtemp()) / "policy"
        >>> policy.save_pretrained(folder)
        >>> sorted(p.name for p in folder.iterdir())
        ['README.md', 'config.json', 'model.safetensors', 'normalizer.json']
        >>> NowWAMPolicy.from_pretrained(folder).recipe["data.image_size"]
        32
    """

    #: attributes that do not change the policy's actions, left out of its evaluation digest
    #: (:func:`nowwam.eval.identity.weights_digest`): the model card gains an evaluation table after saving
    identity_skip = ("card",)

    recipe: dict[str, Any]
    config: dict[str, Any]
    encoders: EncoderSpec
    gripper: dict[str, Any] | None
    card: dict[str, Any]

    # -- building ------------------------------------------------------------------
    @classmethod
    def from_parts(cls, model: torch.nn.Module, config: Mapping[str, Any], encoders: EncoderSpec, normalizer=None,
                   *, gripper: Mapping[str, Any] | str | None = None, card: Mapping[str, Any] | None = None,
                   seed: int = 0) -> "NowWAMPolicy":
        """A policy from a trained model (pass the EMA copy), its config dict, encoder spec and normaliser.

        The encoders are built from ``encoders`` (local folders as given: this
        is the machine that trained it); the model's weights are copied.
        """
        doc = policy_document(config, encoders, gripper, card=card)
        doc["encoders"] = encoders
        weights = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
        backbone = backbone_architecture(model) if getattr(model, "backbone", None) is not None else None
        doc["backbone"] = {"config": backbone}
        return assemble_policy(doc, weights, normalizer, cls=cls, folder=None, where="the model given", seed=seed)

    @property
    def actor(self) -> NowWAMActor:
        """The :class:`~nowwam.modules.policy.NowWAMActor` inside."""
        return next(m for m in self.module if isinstance(m, NowWAMActor))

    # -- saving ----------------------------------------------------------------------
    def save_pretrained(self, save_directory: str | os.PathLike, *, config: dict | None = None,
                        repo_id: str | None = None, push_to_hub: bool = False,
                        model_card_kwargs: dict[str, Any] | None = None, **push_to_hub_kwargs) -> str | None:
        """Write the policy folder (see the module docstring); ``push_to_hub=True`` uploads it after.

        ``config`` must stay None: the document is derived from what the policy holds.
        """
        if config is not None:
            raise ValueError("NowWAMPolicy.save_pretrained: the policy's config.json is derived from the policy "
                             "itself; do not pass config=")
        out = Path(save_directory)
        # written whole beside `out`, then swapped in: a kill mid-save leaves the old folder or the new one
        with swapped_in_folder(out, owned={*FOLDER_FILES, *PART_FOLDERS}) as stage:
            self._save_pretrained(stage, card_extra=model_card_kwargs)
        if push_to_hub:
            return self.push_to_hub(repo_id=repo_id or out.name, model_card_kwargs=model_card_kwargs,
                                    **push_to_hub_kwargs)
        return None

    def _save_pretrained(self, save_directory: Path, card_extra: Mapping[str, Any] | None = None) -> None:
        from safetensors.torch import save as save_bytes

        out = Path(save_directory)
        actor = self.actor
        spec = self.encoders
        spec = store_frozen_parts(self.module[0].encoder, self.module[1].encoder, spec, out)
        config = json.loads(json.dumps(self.config))
        pretrained = config.get("model", {}).get("pretrained")
        if pretrained is not None and _is_local(str(pretrained)):
            config["model"]["pretrained"] = None  # the architecture and weights are in the folder; no local path
        config = shareable_config(config)  # train.out_dir and any other path of this machine: its last component
        doc = policy_document(config, spec, self.gripper, backbone_config=backbone_architecture(actor.model),
                              card=self.card)
        weights = {k: v.detach().cpu().contiguous().clone() for k, v in actor.model.state_dict().items()}
        norm = actor.normalizer
        atomic_write(out / "model.safetensors", save_bytes(weights, metadata={"format": "pt"}))
        atomic_write(out / "normalizer.json", json.dumps(None if norm is None else norm.to_json(), indent=2))
        atomic_write(out / "config.json", json.dumps(doc, indent=2))
        base = config["model"].get("pretrained") if isinstance(config.get("model"), dict) else None
        base = split_revision(base)[0] if base else None
        atomic_write(out / "README.md", model_card(doc, base, **dict(card_extra or {})))

    # -- loading ---------------------------------------------------------------------
    @classmethod
    def from_pretrained(
        cls,
        pretrained_model_name_or_path: str | os.PathLike,
        *,
        revision: str | None = None,
        cache_dir: str | os.PathLike | None = None,
        force_download: bool = False,
        token: str | bool | None = None,
        local_files_only: bool = False,
        expect: Mapping[str, Any] | None = None,
        seed: int = 0,
        device: torch.device | str | None = None,
        precision: str = "fp32",
        **kwargs: Any,
    ) -> "NowWAMPolicy":
        """Load a policy folder, or a hub repository holding one.

        Args:
            pretrained_model_name_or_path: a folder (``str`` or ``Path``) or a hub id
                (``"org/name"``, downloaded with ``snapshot_download``).
            revision, cache_dir, force_download, token, local_files_only: as in huggingface_hub.
            expect: recipe fields the caller will use (``{"data.image_size": 224}``;
                None values ignored); a difference from what the policy is built
                with raises :class:`~nowwam.policy_folder.recipe.RecipeMismatchError`.
            seed: seed of the action head's noise generator.
            device: where to put the policy.
            precision: the actor's inference precision: ``"fp32"``, ``"bf16"`` or
                ``"bf16_fp32_residual"`` (the authors' inference: bf16 weights, fp32 residual stream
                and softmax; see :mod:`nowwam.modules.precision`).
        """
        if kwargs:
            raise TypeError(f"NowWAMPolicy.from_pretrained: unexpected argument(s) {sorted(kwargs)}")
        folder = _resolve_folder(pretrained_model_name_or_path, revision=revision, cache_dir=cache_dir,
                                 force_download=force_download, token=token, local_files_only=local_files_only)
        cfg_path = folder / "config.json"
        if not cfg_path.is_file():
            raise FileNotFoundError(f"{cfg_path} not found: is {folder} a policy folder (NowWAMPolicy.save_pretrained)?")
        check_links(folder, "policy file")  # inside the folder, or inside the cache root of a hub snapshot
        doc = read_document(cfg_path)
        for name in ("model.safetensors", "normalizer.json"):
            if not (folder / name).is_file():
                raise FileNotFoundError(f"{folder / name} is missing: the policy folder is incomplete")
        stats = read_normalizer_json(folder / "normalizer.json")  # its size checked before it is read
        legacy = doc["version"] < 2
        if legacy:
            logger.warning("%s: format version %d names its frozen parts by local paths; re-save it "
                           "(NowWAMPolicy.save_pretrained) to make it portable", cfg_path, doc["version"])
        return assemble_policy(doc, folder / "model.safetensors", stats, cls=cls, folder=None if legacy else folder,
                               where=str(cfg_path), seed=seed, device=device, expect=expect,
                               expect_where=f"policy in {folder}", precision=precision)

    @classmethod
    def _from_pretrained(cls, *, model_id: str, revision: str | None, cache_dir, force_download: bool,
                         local_files_only: bool, token, **model_kwargs) -> "NowWAMPolicy":
        """ModelHubMixin's hook: the same as :meth:`from_pretrained`."""
        return cls.from_pretrained(model_id, revision=revision, cache_dir=cache_dir, force_download=force_download,
                                   local_files_only=local_files_only, token=token, **model_kwargs)


def update_model_card(folder: str | os.PathLike, *, eval_table: str | None = None,
                      trained_on: Mapping[str, Any] | str | None = None) -> Path:
    """Add what became known after saving (the evaluation table, the data) to a policy folder's card.

    Both ``config.json``'s ``card`` entry and ``README.md`` are rewritten
    (atomically); the weights are not touched. Returns the ``README.md`` path.
    """
    folder = Path(folder)
    path = folder / "config.json"
    raw = json.loads(path.read_text(encoding="utf-8"))
    read_document(path)  # refuse to rewrite anything but a valid policy document
    card = dict(raw.get("card") or {})
    card.update({k: v for k, v in {"eval_table": eval_table, "trained_on": trained_on}.items() if v is not None})
    raw["card"] = card
    base = raw.get("config", {}).get("model", {}).get("pretrained")  # save_pretrained kept hub ids only
    atomic_write(path, json.dumps(raw, indent=2))
    atomic_write(folder / "README.md", model_card(raw, split_revision(base)[0] if base else None))
    return folder / "README.md"


def _resolve_folder(name: str | os.PathLike, **hub: Any) -> Path:
    """A local folder made absolute; a hub id through ``snapshot_download`` (honours ``HF_HUB_OFFLINE``, the cache).

    Absolute at once, so that nothing below joins a relative folder to itself
    (``run/policy/run/policy/vae``) or to another working directory.
    """
    if isinstance(name, os.PathLike) or os.path.isdir(name):
        return Path(os.path.abspath(name))
    if not is_hub_id(str(name)):
        raise FileNotFoundError(f"{name}: no such policy folder, and not a hub id ('org/name')")
    from huggingface_hub import snapshot_download

    try:
        return Path(os.path.abspath(snapshot_download(repo_id=str(name), **hub)))
    except Exception as err:  # the hub's errors (offline, not found, gated) do not always say which repository
        rev = f" at revision {hub.get('revision')!r}" if hub.get("revision") else ""
        raise FileNotFoundError(f"policy {name!r}{rev}: not a local folder, and the hub could not provide it: "
                                f"{type(err).__name__}: {err}") from err


def _is_local(value: str) -> bool:
    """Whether a part's name points at local files (on the saving machine) rather than a hub repository."""
    return (value == "." or value.startswith(("./", "../", "/", "~")) or os.path.exists(value)
            or not is_hub_id(value))


def store_frozen_parts(image_encoder, text_encoder, spec: EncoderSpec, out: str | os.PathLike) -> EncoderSpec:
    """Write the frozen parts that came from a local folder into the policy folder ``out``; the spec naming them.

    A part from a local folder is stored (``vae/``; ``text_encoder/`` and ``tokenizer/``) without the
    saving machine's paths and named ``"."``; a hub id is kept with its revision. The same encoders
    always write the same files, so a folder's parts can be re-stored from their source.

    Args:
        image_encoder / text_encoder: the built encoders (``EncoderSpec.build()``), with ``save_pretrained``.
        spec: how they were built.
        out: the policy folder.
    """
    out = Path(out)
    if spec.vae is not None and _is_local(spec.vae):
        with tempfile.TemporaryDirectory() as tmp:
            image_encoder.save_pretrained(tmp, subfolder="vae")
            _copy_tree(Path(tmp), out)
        spec = replace(spec, vae=".")
    if spec.text_encoder is not None and _is_local(spec.text_encoder):
        with tempfile.TemporaryDirectory() as tmp:
            text_encoder.save_pretrained(tmp)
            _copy_tree(Path(tmp), out)
        spec = replace(spec, text_encoder=".")
    return spec


def _copy_tree(src: Path, dst: Path) -> None:
    """Copy every file of ``src`` under ``dst`` through :func:`atomic_write`, without the saving machine's paths."""
    for path in sorted(p for p in src.rglob("*") if p.is_file()):
        target = dst / path.relative_to(src)
        target.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(target, shareable_part_file(path.name, path.read_bytes()), root=dst)


def model_card(doc: Mapping[str, Any], base_model: str | None = None, **extra: Any) -> str:
    """``README.md`` of a policy folder: hub metadata, what it was trained on, its recipe and evaluation table."""
    card = {**dict(doc.get("card") or {}), **extra}
    data = ModelCardData(library_name="nowwam", tags=["robotics", "nowwam", "vision-language-action"],
                         base_model=base_model, pipeline_tag="robotics")
    lines = ["---", data.to_yaml(), "---", "", f"# {card.get('name', 'NowWAM policy')}", "",
             "A NowWAM vision-language-action policy (a generative image backbone with a depth-matched action "
             "expert) saved with `nowwam`. Load it with:", "", "```python",
             "from nowwam.policy_folder import NowWAMPolicy", "",
             "policy = NowWAMPolicy.from_pretrained(\"<this folder or hub id>\")  # images + instruction + state "
             "-> ('vla_action', 'chunk')", "```", "", "## Trained on", ""]
    trained = card.get("trained_on")
    if isinstance(trained, Mapping):
        lines += [f"- **{k}**: {v}" for k, v in trained.items()]
    elif trained:
        lines.append(str(trained))
    else:
        train = doc.get("config", {}).get("train", {})
        lines.append(f"- steps: {train.get('steps', '?')}, batch {train.get('batch_size', '?')}")
    if doc.get("gripper"):
        lines.append(f"- gripper convention of the data: `{doc['gripper']['convention']}` "
                     f"(action dim {doc['gripper']['index']}); the policy sends the simulator -1 / +1")
    lines += ["", "## Recipe (checked on load)", "", "| field | value |", "|---|---|"]
    lines += [f"| `{k}` | `{v}` |" for k, v in doc.get("recipe", {}).items()]
    enc = doc.get("encoders", {})
    lines += ["", "## Frozen parts", "",
              f"- VAE: {_part(enc.get('vae'))}",
              f"- text encoder: {_part(enc.get('text_encoder'))}"]
    if card.get("eval_table"):
        lines += ["", "## Evaluation", "", "```", str(card["eval_table"]).rstrip(), "```"]
    return "\n".join(lines) + "\n"


def _part(value: str | None) -> str:
    if value is None:
        return "the seeded tiny random encoder"
    if value == "." or value.startswith("./"):
        return "stored in this folder"
    repo, revision = split_revision(value)
    return f"hub `{repo}`" + (f" at revision `{revision}`" if revision else " (default branch)")
