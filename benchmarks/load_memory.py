"""Peak memory of loading a pretrained backbone, pruned: diffusers' full load then prune vs the streamed kept blocks.

A scaled-down FLUX.2 (8 double + 16 single blocks, keeping the authors' 5 + 10) and Z-Image (24 layers,
keeping 12) are saved with ``save_pretrained`` in bf16 (as the real checkpoints are stored), then each
load path runs in a fresh interpreter, which reports its peak resident memory above what it held after
the imports (``VmHWM`` after resetting it through ``/proc/self/clear_refs``; it counts the pages of the
mmapped safetensors file that were read, as the kernel does), the time, the loaded parameters' bytes and a digest of the loaded tensors
(equal digests: the same tensors). What matters is the ratio to the full / kept model's size, which the
real klein-4B (3.876 B full, 2.649 B kept) shares: old fp32 needs the full fp32 model plus the stored
tensors; the streamed path needs the kept model in the dtype asked for.

    OMP_NUM_THREADS=1 python benchmarks/load_memory.py [--width 512] [--family flux2 zimage]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import format_table, machine

__all__ = ["run", "main"]

_MB = 1 << 20
PATHS = (("diffusers full load, then prune", False, "float32"), ("streamed kept blocks", True, "float32"),
         ("diffusers full load, then prune", False, "bfloat16"), ("streamed kept blocks", True, "bfloat16"))


def _configs(width: int) -> dict[str, tuple[dict, dict, int]]:
    heads = width // 64
    flux = dict(patch_size=1, in_channels=128, num_layers=8, num_single_layers=16, attention_head_dim=64,
                num_attention_heads=heads, joint_attention_dim=width, timestep_guidance_channels=256, mlp_ratio=3.0,
                axes_dims_rope=(16, 16, 16, 16), rope_theta=2000, guidance_embeds=False)
    zimage = dict(all_patch_size=(2,), all_f_patch_size=(1,), in_channels=16, dim=width, n_layers=24,
                  n_refiner_layers=2, n_heads=heads, n_kv_heads=heads, norm_eps=1e-5, qk_norm=True,
                  cap_feat_dim=width, rope_theta=256.0, t_scale=1000.0, axes_dims=[16, 24, 24], axes_lens=[512, 64, 64])
    return {"flux2": (flux, {"keep_double": 5, "keep_single": 10}, 8 + 16),
            "zimage": (zimage, {"keep_layers": 12}, 24)}


def _status_mb(field: str) -> float:
    """``VmRSS`` / ``VmHWM`` (peak RSS) of this process, from ``/proc/self/status`` (Linux)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024  # kB
    raise RuntimeError(f"/proc/self/status has no {field}")


def _reset_peak() -> None:
    # "5" resets the peak RSS (VmHWM) to the current RSS (Linux >= 4.0): the imports' transient peak is not counted
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def _child(family: str, folder: str, low_memory: bool, dtype: str, keep: dict) -> dict:
    import torch

    from nowwam.modules.backbones import Flux2Backbone, ZImageBackbone

    cls = {"flux2": Flux2Backbone, "zimage": ZImageBackbone}[family]
    import safetensors.torch  # noqa: F401 - what the load imports, imported before the baseline

    _reset_peak()
    before, anon_before = _status_mb("VmRSS"), _status_mb("RssAnon")
    start = time.perf_counter()
    backbone = cls.from_pretrained(folder, subfolder=None, torch_dtype=getattr(torch, dtype), low_memory=low_memory,
                                   **keep)
    seconds = time.perf_counter() - start
    # read every tensor once before the peak is taken: a tensor still backed by the mmapped file
    # becomes resident only when used, and a model is loaded to be used
    digest = hashlib.sha256()
    for name, t in backbone.transformer.state_dict().items():
        digest.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        digest.update(hashlib.sha256(t.contiguous().view(torch.uint8).numpy()).digest())
    peak = _status_mb("VmHWM")
    anon = _status_mb("RssAnon") - anon_before
    size = sum(t.numel() * t.element_size() for t in backbone.transformer.state_dict().values())
    return {"peak_mb": peak - before, "anon_mb": anon, "seconds": seconds, "loaded_mb": size / _MB, "digest": digest.hexdigest()[:12]}


def run(families=("flux2", "zimage"), width: int = 512) -> str:
    """Save each scaled-down model, load it every way in a fresh process, return the table."""
    import torch
    from diffusers import Flux2Transformer2DModel, ZImageTransformer2DModel

    classes = {"flux2": Flux2Transformer2DModel, "zimage": ZImageTransformer2DModel}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for family in families:
            cfg, keep, blocks = _configs(width)[family]
            torch.manual_seed(0)
            model = classes[family](**cfg).to(torch.bfloat16)
            full_fp32 = sum(p.numel() for p in model.parameters()) * 4 / _MB
            folder = Path(tmp) / family
            model.save_pretrained(folder)
            stored = sum(f.stat().st_size for f in folder.glob("*.safetensors")) / _MB
            del model
            for label, low_memory, dtype in PATHS:
                env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                                     os.environ.get("PYTHONPATH", "")])}
                out = subprocess.run([sys.executable, __file__, "--child", family, str(folder), str(int(low_memory)),
                                      dtype, json.dumps(keep)], capture_output=True, text=True, env=env, check=True)
                r = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append([family, label, dtype, f"{r['peak_mb']:.0f}", f"{r['anon_mb']:.0f}", f"{r['loaded_mb']:.0f}",
                             f"{r['peak_mb'] / r['loaded_mb']:.2f}", f"{full_fp32:.0f}", f"{stored:.0f}",
                             f"{r['seconds']:.2f}", r["digest"]])
            rows[-4][0] += f" ({blocks} blocks, keep {'+'.join(str(v) for v in keep.values())})"
    return "\n".join([f"machine: {machine()}", "", format_table(
        ["model", "path", "dtype", "peak RSS MB", "private MB after", "loaded MB", "peak / loaded", "full fp32 MB", "stored MB",
         "time s", "tensors digest"], rows)])


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        family, folder, low_memory, dtype, keep = argv[1:6]
        print(json.dumps(_child(family, folder, bool(int(low_memory)), dtype, json.loads(keep))))
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--family", nargs="+", choices=["flux2", "zimage"], default=["flux2", "zimage"])
    p.add_argument("--width", type=int, default=512, help="model width (a multiple of 64)")
    args = p.parse_args(argv)
    print(run(args.family, args.width))


if __name__ == "__main__":
    main()
