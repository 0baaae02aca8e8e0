"""Gradients of an FSDP2-sharded NowWAM against the unsharded model (run under torchrun, gloo).

Usage: torchrun --nproc_per_node=2 fsdp_grads.py
Prints one JSON line per setting (rank 0): {"setting": ..., "worst_rel": ..., "max_abs": ..., "no_grad": [...]}.
Each rank trains on its half of one batch; the reduce-scattered gradient shards, gathered, must equal the
gradient of the unsharded model on the whole batch.
"""
from __future__ import annotations

import json

import torch
import torch.distributed as dist

from nowwam.training import ExperimentConfig, apply_overrides, build_loss, build_model
from nowwam.training.fsdp import shard_nowwam
from tests.training.toy_run import toy_dataset

SETTINGS = {
    "generic expert, visual loss": [],
    "generic expert, no visual loss": ["loss.visual_loss=false"],
    "mirrored expert, visual loss": ["model.expert_style=mirrored"],
    "zimage backbone, visual loss": ["model.backbone=zimage"],
}


def loss_total(loss, batch) -> torch.Tensor:
    out = loss(batch)
    return sum(v for k, v in out.items() if k.startswith("loss_"))


def main() -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    for name, overrides in SETTINGS.items():
        cfg = ExperimentConfig()
        cfg.model.chunk_size, cfg.eval.chunk_execute = 4, 4  # execute <= chunk (ExperimentConfig.check)
        apply_overrides(cfg, overrides)
        torch.manual_seed(0)
        ref = build_model(cfg.model)
        torch.manual_seed(0)
        model = build_model(cfg.model)
        ref_loss = build_loss(ref, cfg.loss, apply_noiser=False)
        loss = build_loss(model, cfg.loss, apply_noiser=False)
        data = toy_dataset(ref, 4 * world)
        if cfg.model.backbone == "zimage":  # its latent shape
            lat = ref.backbone.latent_channels
            data["observation", "latent"] = torch.randn(4 * world, lat, 4, 4, generator=torch.Generator().manual_seed(1))
            data["observation", "text_embeds"] = torch.randn(4 * world, 6, ref.backbone.text_dim,
                                                             generator=torch.Generator().manual_seed(2))
        gen = torch.Generator().manual_seed(0)
        for noiser in (ref_loss.visual_noiser, ref_loss.action_noiser):
            noiser.generator = gen
        batch = ref_loss.action_noiser(ref_loss.visual_noiser(data))
        loss_total(ref_loss, batch).backward()
        shard_nowwam(model, visual_loss=loss.visual_loss)
        loss_total(loss, batch[rank * 4 : (rank + 1) * 4]).backward()
        worst, max_abs, no_grad = 0.0, 0.0, []
        for (n, p), (_, q) in zip(model.named_parameters(), ref.named_parameters()):
            if (p.grad is None) != (q.grad is None):
                raise AssertionError(f"{name}: {n} has a gradient in one model only")
            if p.grad is None:
                no_grad.append(n)
                continue
            full = p.grad.full_tensor()
            diff = float((full - q.grad).abs().max())
            max_abs = max(max_abs, diff)
            worst = max(worst, diff / (float(q.grad.abs().max()) + 1e-12))
        if rank == 0:
            print(json.dumps({"setting": name, "worst_rel": worst, "max_abs": max_abs, "no_grad": no_grad}),
                  flush=True)
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
