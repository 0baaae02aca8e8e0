"""The pocket stack that ships inside the repository, and how it is made and checked.

Building the stack (``tutorials/pretrain_pocket.py``) takes longer than a
newcomer's first run, so a built one is committed under ``nowwam/pocket/shipped``
and ``tutorials/train_libero.py`` adapts it by default. It is an ordinary
``Flux2KleinPipeline`` folder, loaded by the same ``from_pretrained`` calls as
the real klein, with three differences from a fresh build:

* the VAE and transformer weights are stored in float16 (half the bytes; every
  loader upcasts them to the float32 model it builds), so the whole stack stays
  a few MB;
* ``held_out_frames.safetensors`` holds a few of the build's held-out frames
  (whole episodes the VAE and DiT never trained on) and their caption index;
* ``pocket.json`` is also the manifest: the command, the commit and the frames
  it was built from, and the metrics :func:`measure_stack` measured on those
  frames *after* loading the shipped folder back.

``tests/pocket/test_shipped.py`` re-measures the committed folder and compares.

Tutorial infrastructure, not part of the library API (see :mod:`nowwam.pocket`).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import torch

__all__ = ["SHIPPED_DIR", "HELD_OUT_FILE", "shipped_stack", "measure_stack", "ship_stack"]

#: The committed stack.
SHIPPED_DIR = Path(__file__).resolve().parent / "shipped"
#: Held-out frames inside a shipped stack: ``images`` uint8 ``[N, 3, S, 2S]``, ``task`` int64 ``[N]``.
HELD_OUT_FILE = "held_out_frames.safetensors"
_META = "pocket.json"
_PARTS = ("transformer", "vae", "text_encoder", "tokenizer")
#: Noise seed of the flow-loss metrics (the same noise at every measurement).
_METRIC_SEED = 1234


def shipped_stack(folder: str | os.PathLike = SHIPPED_DIR) -> tuple[Path, dict] | None:
    """``(folder, manifest)`` of a complete shipped stack, else None.

    Examples:
        >>> shipped_stack("/nonexistent") is None
        True
    """
    folder = Path(folder)
    meta_path = folder / _META
    if not meta_path.is_file() or not all((folder / part).is_dir() for part in _PARTS):
        return None
    return folder, json.loads(meta_path.read_text())


def _load_held_out(folder: Path) -> tuple[torch.Tensor, torch.Tensor]:
    from safetensors.torch import load_file

    path = folder / HELD_OUT_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no held-out frames; measure_stack needs a stack written by ship_stack")
    tensors = load_file(path)
    images, task = tensors.get("images"), tensors.get("task")
    if images is None or task is None:
        raise ValueError(f"{path}: expected tensors 'images' and 'task', found {sorted(tensors)}")
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"{path}: 'images' must be uint8 [N, 3, S, 2S], got {images.dtype} {tuple(images.shape)}")
    if task.shape != images.shape[:1]:
        raise ValueError(f"{path}: 'task' must be [N] = {images.shape[0]}, got {tuple(task.shape)}")
    return images, task.long()


@torch.no_grad()
def measure_stack(folder: str | os.PathLike, images: torch.Tensor | None = None, task: torch.Tensor | None = None,
                  instructions: list[str] | None = None) -> dict[str, float]:
    """Load a stack through the library's ``from_pretrained`` paths and measure it on held-out frames.

    Args:
        folder: a pocket stack folder.
        images, task, instructions: the frames (uint8 ``[N, 3, S, 2S]``), their caption
            index and the captions; default: the folder's ``held_out_frames.safetensors``
            and its manifest's ``held_out_instructions``.

    Returns:
        ``vae_psnr`` (reconstruction, dB) and the DiT's rectified-flow loss on the
        frames with their own caption (``flow_loss_captioned``), the empty one
        (``flow_loss_null``) and another task's (``flow_loss_wrong_caption``); the
        same seeded noise every time, so a rerun on the same machine gives the
        same numbers to float precision.
    """
    from nowwam.modules.backbones import Flux2Backbone
    from nowwam.modules.encoders import Flux2LatentEncoder, Qwen3TextEncoder
    from nowwam.pocket.build import caption_use
    from nowwam.pocket.vae import reconstruction_psnr

    folder = Path(folder)
    meta = json.loads((folder / _META).read_text())
    if images is None:
        images, task = _load_held_out(folder)
        instructions = meta["held_out_instructions"]
    if task is None or instructions is None:
        raise ValueError("measure_stack: pass images, task and instructions together")
    if int(task.max()) >= len(instructions) or int(task.min()) < 0:
        raise ValueError(f"measure_stack: task indices must be in [0, {len(instructions)}), got "
                         f"[{int(task.min())}, {int(task.max())}]")
    image_enc = Flux2LatentEncoder.from_pretrained(folder)
    backbone = Flux2Backbone.from_pretrained(folder, state_dim=None).eval()
    text_enc = Qwen3TextEncoder.from_pretrained(folder, hidden_layers=tuple(meta["text_hidden_layers"]),
                                                max_length=meta["text_max_length"])
    pixels = images.float().div(127.5).sub(1)
    latents = torch.cat([image_enc.encode(pixels[i : i + 32]) for i in range(0, len(pixels), 32)])
    text, mask = text_enc.encode(list(instructions))
    null_text, null_mask = text_enc.encode([""])
    use = caption_use(backbone, latents, task, text, mask, null_text, null_mask, seed=_METRIC_SEED)
    return {"vae_psnr": reconstruction_psnr(image_enc.vae, images),
            "flow_loss_captioned": use["held_out_loss_captioned"], "flow_loss_null": use["held_out_loss_null"],
            "flow_loss_wrong_caption": use["held_out_loss_wrong_caption"]}


def _git_commit(repo: Path) -> str:
    try:
        head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return head + (" (with uncommitted changes)" if dirty else "")


def _pick_held_out(task: torch.Tensor, count: int, seed: int = 0) -> torch.Tensor:
    """``count`` indices spread over the tasks: one per task in turn, in a seeded order."""
    g = torch.Generator().manual_seed(seed)
    order = torch.randperm(len(task), generator=g)
    per_task: dict[int, list[int]] = {}
    for i in order.tolist():
        per_task.setdefault(int(task[i]), []).append(i)
    picked: list[int] = []
    while len(picked) < min(count, len(task)):
        for pool in per_task.values():
            if pool and len(picked) < count:
                picked.append(pool.pop())
    return torch.tensor(sorted(picked), dtype=torch.long)


def ship_stack(stack: str | os.PathLike, dest: str | os.PathLike, frames, held_idx: torch.Tensor, *,
               command: str, held_out_frames: int = 24) -> Path:
    """Write a compact copy of a built stack to ``dest`` (replaced atomically) with its manifest.

    Args:
        stack: a built stack folder (``build_pocket``'s output).
        dest: where the shipped copy goes (``SHIPPED_DIR`` for the repository's).
        frames: the :class:`~nowwam.pocket.data.PocketFrames` the stack was built from.
        held_idx: the build's held-out frame indices.
        command: the command line that built it (recorded in the manifest).
        held_out_frames: how many held-out frames to keep for :func:`measure_stack`.
    """
    from diffusers import AutoencoderKLFlux2, Flux2Transformer2DModel
    from safetensors.torch import save_file

    from nowwam.pocket.build import _file_sha256

    stack, dest = Path(stack), Path(dest)
    meta = json.loads((stack / _META).read_text())
    tmp = dest.with_name(dest.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for part in ("text_encoder", "tokenizer", "scheduler"):
        shutil.copytree(stack / part, tmp / part)
    shutil.copy(stack / "model_index.json", tmp / "model_index.json")
    AutoencoderKLFlux2.from_pretrained(stack / "vae").half().save_pretrained(tmp / "vae")
    Flux2Transformer2DModel.from_pretrained(stack / "transformer").half().save_pretrained(tmp / "transformer")
    for png in ("reconstructions.png", "samples.png"):
        if (stack / png).exists():
            shutil.copy(stack / png, tmp / png)

    picked = held_idx[_pick_held_out(frames.task_index[held_idx], held_out_frames)]
    used = sorted(set(frames.task_index[picked].tolist()))
    remap = {old: new for new, old in enumerate(used)}
    task = torch.tensor([remap[int(t)] for t in frames.task_index[picked]], dtype=torch.long)
    images = frames.images[picked].contiguous()
    save_file({"images": images, "task": task}, str(tmp / HELD_OUT_FILE))
    instructions = [frames.instructions[k] for k in used]
    meta.update(
        vae_sha256=_file_sha256(next((tmp / "vae").glob("*.safetensors"))),
        held_out_instructions=instructions,
        build={
            "command": command,
            "commit": _git_commit(Path(__file__).resolve().parents[2]),
            "frames": {"count": len(frames), "tasks": len(frames.instructions), "render": meta["config"]["render"],
                       "fingerprint": frames.fingerprint},
            "weights_dtype": "float16 (upcast to float32 on load)",
        },
    )
    (tmp / _META).write_text(json.dumps(meta, indent=1, default=list))
    shipped = measure_stack(tmp)  # through from_pretrained, after the float16 round trip
    meta["shipped_metrics"] = {**shipped, "held_out_frames": int(len(images)),
                               "held_out_episodes": int(frames.episode[picked].unique().numel())}
    meta["shipped_bytes"] = sum(p.stat().st_size for p in tmp.rglob("*.safetensors"))
    (tmp / _META).write_text(json.dumps(meta, indent=1, default=list))
    old = dest.with_name(dest.name + ".old")
    if dest.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(dest, old)
    os.replace(tmp, dest)
    if old.exists():
        shutil.rmtree(old)
    return dest
