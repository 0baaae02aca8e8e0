"""A deterministic tiny training run used by the trainer tests (also under torchrun).

Usage: python toy_run.py OUT_DIR STEPS [CKPT_EVERY] [SLEEP_S]
Prints one JSON line per step: {"step": k, "loss": ...} (rank 0 only).
Environment: TOY_OVERRIDES ("train.parallel=fsdp ..."), TOY_CRASH_AT (every rank
exits abruptly, without cleanup, after that step), TOY_CRASH_IN_SAVE (the same in the
middle of that step's sharded save), TOY_START=1 (Trainer.start instead of
maybe_resume), TOY_TRAIN=1 (then Trainer.train() instead of the step loop), TOY_EMA=1 (print the EMA
weights' sum and abs-sum at the end as {"ema": [...]}).
"""
from __future__ import annotations

import json
import os
import sys
import time

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer

from nowwam.training import EpochShuffleSampler, ExperimentConfig, Trainer, apply_overrides, build_loss, build_model


def toy_dataset(model, n: int = 16) -> TensorDict:
    g = torch.Generator().manual_seed(123)
    bb = model.backbone
    mask = torch.ones(n, 6, dtype=torch.bool)
    mask[::2, 4:] = False
    return TensorDict(
        {
            "observation": {
                "latent": torch.randn(n, bb.latent_channels, 2, 4, generator=g),
                "state": torch.randn(n, bb.state_dim, generator=g),
                "text_embeds": torch.randn(n, 6, bb.text_dim, generator=g) * mask[..., None],
                "text_mask": mask,
            },
            "vla_action": {"chunk": torch.rand(n, model.chunk_size, model.action_dim, generator=g) * 2 - 1},
            "action_is_pad": torch.zeros(n, model.chunk_size, dtype=torch.bool),
        },
        batch_size=[n],
    )


def make_trainer(out_dir: str, steps: int, ckpt_every: int = 0, overrides: tuple[str, ...] = (),
                 batch_transform=None) -> Trainer:
    """The toy trainer; ``overrides`` are ``section.field=value`` strings applied last."""
    cfg = ExperimentConfig()
    cfg.model.chunk_size, cfg.eval.chunk_execute = 4, 4  # execute <= chunk (ExperimentConfig.check)
    cfg.optim.lr, cfg.optim.warmup_steps, cfg.optim.ema_decay = 3e-3, 2, 0.9
    cfg.train.steps, cfg.train.batch_size, cfg.train.ckpt_every = steps, 4, ckpt_every
    cfg.train.out_dir, cfg.train.device, cfg.train.keep_last = out_dir, "cpu", 2
    apply_overrides(cfg, overrides)
    torch.manual_seed(0)  # model init, identical on every rank
    model = build_model(cfg.model)
    loss = build_loss(model, cfg.loss, apply_noiser=False)
    rb = ReplayBuffer(storage=LazyTensorStorage(16), sampler=EpochShuffleSampler(seed=7), batch_size=4)
    rb.extend(toy_dataset(model))
    return Trainer(loss, rb, cfg, batch_transform=batch_transform)


if __name__ == "__main__":
    out, steps = sys.argv[1], int(sys.argv[2])
    ckpt_every = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    sleep_s = float(sys.argv[4]) if len(sys.argv) > 4 else 0.0
    torch.set_num_threads(1)
    crash_at = int(os.environ.get("TOY_CRASH_AT", 0))
    trainer = make_trainer(out, steps, ckpt_every, overrides=tuple(os.environ.get("TOY_OVERRIDES", "").split()))
    crash_in_save = int(os.environ.get("TOY_CRASH_IN_SAVE", 0))
    if crash_in_save:  # die after the shards are written, before the manifest and the rename
        from nowwam.training import checkpoint_sharded

        real_save = checkpoint_sharded.dcp.save

        def dying_save(*args, **kwargs):
            real_save(*args, **kwargs)
            if trainer.step == crash_in_save:
                os._exit(18)

        checkpoint_sharded.dcp.save = dying_save
    if os.environ.get("TOY_START"):
        trainer.start()  # run-folder checks, stale temp files removed, resume
    else:
        trainer.maybe_resume()
    if os.environ.get("TOY_TRAIN"):
        for m in trainer.train():
            if trainer.rank == 0:
                print(json.dumps({"step": m["step"], "loss": m["loss"]}), flush=True)
    while trainer.step < steps:
        m = trainer.train_step()
        if ckpt_every and trainer.step % ckpt_every == 0:
            trainer.save()
        if trainer.rank == 0:
            print(json.dumps({"step": trainer.step, "loss": m["loss"]}), flush=True)
        if trainer.step == crash_at:
            os._exit(17)  # a crash: no cleanup, no barrier, no process-group shutdown
        time.sleep(sleep_s)
    if os.environ.get("TOY_EMA"):
        model = trainer.gather_eval_model()  # a collective with FSDP
        if trainer.rank == 0:
            flat = torch.cat([p.detach().flatten().cpu() for p in model.parameters()])
            print(json.dumps({"ema": [float(flat.sum()), float(flat.abs().sum())]}), flush=True)
    if torch.distributed.is_initialized():
        torch.distributed.barrier()  # gloo: no rank tears the group down while another still uses it
        torch.distributed.destroy_process_group()
