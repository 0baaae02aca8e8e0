"""A small, replaceable trainer: replay buffer -> noisers -> NowWAMLoss -> AdamW.

Every piece is a plain object the user can swap: the replay buffer (any TorchRL
buffer whose ``sample()`` returns a TensorDict batch), the loss (any
``LossModule`` returning ``loss_*`` terms), the logger (any TorchRL logger) and
the evaluation hook (any callable).

Randomness is a pure function of ``(seed, step)``: the batch comes from an
:class:`~nowwam.training.EpochShuffleSampler` and the visual/action noise from a
generator seeded per step. This makes resume exact and lets ``torchrun``
processes agree on one global batch and its noise while each rank reads,
transforms and noises only its own slice (:mod:`nowwam.batch_slice`).
``train.parallel="ddp"`` replicates the weights and averages gradients with
an all-reduce; ``"fsdp"`` shards weights, gradients, optimiser state and EMA
with FSDP2 (:mod:`nowwam.training.fsdp`) and writes sharded checkpoints
(:mod:`nowwam.training.checkpoint_sharded`). See ``docs/distributed.md``.
"""
from __future__ import annotations

import contextlib
import copy
import itertools
import math
import os
import random
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm.auto import tqdm

from nowwam.batch_slice import batch_slice
from nowwam.training.checkpoint import (
    latest_valid_checkpoint,
    nonfinite_entries,
    read_checkpoint_state,
    rotate_checkpoints,
    save_checkpoint,
)
from nowwam.training.config import ExperimentConfig, resume_conflicts
from nowwam.training.metrics_log import MetricsLog
from nowwam.training.resume_state import check_resume_state
from nowwam.training.run_dir import lock_run_dir, on_main_rank, prepare_run_dir

__all__ = ["Trainer", "lr_lambda", "NonFiniteError", "ResumeConfigError"]

#: what a checkpoint must hold to resume from it (a sharded one keeps "loss" and "optimizer" in its DCP files)
_STATE_KEYS = ("step", "config", "loss", "optimizer", "scheduler", "rng")
_SHARDED_STATE_KEYS = ("step", "config", "scheduler", "rng")


class NonFiniteError(FloatingPointError):
    """A NaN/inf loss or gradient norm (``train.nonfinite="stop"``) or a checkpoint that would hold one."""


class ResumeConfigError(ValueError):
    """The run folder's checkpoint was trained with a config that differs in a fatal field."""


def lr_lambda(warmup_steps: int, total_steps: int, schedule: str, min_ratio: float = 0.0,
              warmup_offset: int = 1) -> Callable[[int], float]:
    """Linear warm-up ``(step + warmup_offset) / warmup_steps``, then constant or cosine decay to ``min_ratio``.

    ``warmup_offset=0`` is the authors' factor ``step / warmup_steps`` (the
    first step runs at rate 0).

    Examples:
        >>> f = lr_lambda(2, 10, "cosine")
        >>> [round(f(s), 2) for s in (0, 1, 2, 6, 10)]
        [0.5, 1.0, 1.0, 0.5, 0.0]
        >>> g = lr_lambda(4, 10, "constant", warmup_offset=0)
        >>> [g(s) for s in (0, 1, 3, 4)]
        [0.0, 0.25, 0.75, 1.0]
    """
    if schedule not in ("constant", "cosine"):
        raise ValueError(f"unknown LR schedule {schedule!r}; expected 'constant' or 'cosine'")

    def f(step: int) -> float:
        if step < warmup_steps:
            return (step + warmup_offset) / warmup_steps
        if schedule == "constant":
            return 1.0
        progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return f


def _dist_info() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


class Trainer:
    """Train a NowWAM objective.

    Args:
        loss: the objective (``NowWAMLoss``); its ``model`` is optimised.
        replay_buffer: ``sample(global_batch_size)`` yields the global batch;
            give it an :class:`EpochShuffleSampler` for exact resume and for
            per-rank reads (with another sampler every rank reads the whole
            global batch and keeps its slice).
        cfg: the experiment config (``optim`` and ``train`` sections are used).
        logger: optional TorchRL logger (``CSVLogger``, ``TensorboardLogger``,
            ``WandbLogger``); rank 0 logs.
        eval_fn: optional ``eval_fn(model, step) -> dict[str, float]`` called every
            ``train.eval_every`` steps with the EMA weights (or the live ones).
        batch_transform: optional callable applied to each sampled batch (the
            rank's slice) before noising (e.g. image augmentation). Random
            draws should go through :func:`nowwam.batch_slice.draw_global`
            (as :class:`~nowwam.data.online_augment.AugmentAndEncode` does) so
            that the slices equal the one-process batch.
        extra_state: modules saved with every checkpoint (e.g. the action/state
            normalisers, so evaluation un-normalises exactly as training did).
        data_identity: what defines the training data outside the config
            (e.g. ``{"dataset": fingerprint, "encoders": {...}}``; JSON-like
            values). Stored with every checkpoint; resuming with other values
            is refused like a fatal config change.
    """

    def __init__(
        self,
        loss: nn.Module,
        replay_buffer,
        cfg: ExperimentConfig,
        *,
        logger=None,
        eval_fn: Callable[[nn.Module, int], dict[str, float]] | None = None,
        batch_transform: Callable[[TensorDictBase], TensorDictBase] | None = None,
        extra_state: dict[str, nn.Module] | None = None,
        data_identity: dict[str, Any] | None = None,
    ) -> None:
        self.cfg = cfg
        tc = cfg.check().train
        self.parallel = tc.parallel
        self.rank, self.world_size = _dist_info()
        if self.parallel == "fsdp" and not dist.is_initialized() and "MASTER_ADDR" not in os.environ:
            raise ValueError("train.parallel=fsdp needs a process group: launch with torchrun (e.g. "
                             "`torchrun --nproc_per_node=2 train.py ...`, also for one process) or call "
                             "torch.distributed.init_process_group first.")
        if (self.world_size > 1 or self.parallel == "fsdp") and not dist.is_initialized():
            dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
            self.rank, self.world_size = _dist_info()
        if tc.batch_size % (self.world_size * tc.grad_accum):
            raise ValueError(
                f"train.batch_size={tc.batch_size} must be divisible by world_size ({self.world_size}) x "
                f"grad_accum ({tc.grad_accum})."
            )
        device = tc.device
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        if device == "cuda" and self.world_size > 1:
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
        self.device = torch.device(device)
        if self.device.type == "cuda" and self.device.index is not None:
            torch.cuda.set_device(self.device)  # NCCL collectives and FSDP's default mesh use the current device
        self._eval_template: nn.Module | None = None  # FSDP: rank 0's unsharded CPU copy, filled for evaluation
        self._eval_copy: nn.Module | None = None
        self._saved_step: int | None = None
        if self.parallel == "fsdp" and self.rank == 0:
            self._eval_template = copy.deepcopy(loss.model).cpu().requires_grad_(False)
        self.loss = loss.to(self.device)
        self.model = loss.model
        if self.parallel == "fsdp":
            from nowwam.training.fsdp import shard_nowwam  # noqa: PLC0415 - FSDP only when asked for

            shard_nowwam(self.model, visual_loss=bool(getattr(loss, "visual_loss", True)))
        self.rb = replay_buffer
        self.logger = logger if self.rank == 0 else None
        self.eval_fn = eval_fn
        self.batch_transform = batch_transform
        self.extra_state = extra_state or {}
        self.data_identity = dict(data_identity or {})
        oc = cfg.optim
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(params, lr=oc.lr, betas=tuple(oc.betas), weight_decay=oc.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lr_lambda(oc.warmup_steps, tc.steps, oc.schedule, oc.min_lr_ratio,
                                      oc.warmup_offset)
        )
        self.ema = None
        if oc.ema_decay is not None and self.parallel == "fsdp":
            from nowwam.training.fsdp import ShardedEMA  # noqa: PLC0415

            self.ema = ShardedEMA(self.model, oc.ema_decay)  # each rank averages its own shards
        elif oc.ema_decay is not None:
            self.ema = AveragedModel(self.model, multi_avg_fn=get_ema_multi_avg_fn(oc.ema_decay), use_buffers=True)
        self.step = 0
        self.skipped_steps = 0  # non-finite steps skipped (train.nonfinite="skip"), over the whole run
        self._skips_in_a_row = 0
        self._started = False
        self._lock = None  # the run folder's lock (rank 0), taken by start()
        self.out_dir = Path(tc.out_dir)
        self.history: list[dict[str, float]] = []
        #: every step of the run, across resumes, once (rank 0 writes it)
        self.metrics_log = MetricsLog(self.out_dir / "loss_curve.csv")

    @property
    def _collective_device(self) -> torch.device:
        """Where small tensors for collectives live: NCCL only reduces CUDA tensors."""
        return self.device if dist.is_initialized() and dist.get_backend() == "nccl" else torch.device("cpu")

    # -- checkpointing -----------------------------------------------------------
    def _common_state(self) -> dict[str, Any]:
        sampler = getattr(self.rb, "sampler", None)
        return {
            "step": self.step,
            "config": self.cfg.to_dict(),
            "scheduler": self.scheduler.state_dict(),
            "sampler": sampler.state_dict() if sampler is not None else None,
            "extra": {k: m.state_dict() for k, m in self.extra_state.items()},
            "skipped_steps": self.skipped_steps,
            "data_identity": self.data_identity,
            "rng": {  # tensors and plain containers only: loadable with weights_only=True
                "torch": torch.get_rng_state(),
                "numpy": _numpy_rng_to_tensors(np.random.get_state()),
                "python": random.getstate(),
                "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            },
        }

    def state_dict(self) -> dict[str, Any]:
        """The whole state in one dict (``train.parallel="ddp"``; FSDP checkpoints are sharded, see :meth:`save`)."""
        if self.parallel == "fsdp":
            raise RuntimeError("Trainer.state_dict: with train.parallel=fsdp the state is sharded; use save() "
                               "(a collective) or gather_eval_model()")
        return {
            **self._common_state(),
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
        }

    def _sharded_tensors(self) -> dict[str, Any]:
        """What DCP saves and loads: this rank's shards of the weights, optimiser state and EMA."""
        from torch.distributed.checkpoint.state_dict import get_model_state_dict, get_optimizer_state_dict

        out = {"model": get_model_state_dict(self.model), "optim": get_optimizer_state_dict(self.model, self.optimizer)}
        if self.ema is not None:
            out["ema"] = self.ema.state_dict()
        return out

    def _loss_rest(self) -> dict[str, Any]:
        """The loss module's own state, outside the model (the model is in the DCP files)."""
        return {k: v for k, v in self.loss.state_dict().items() if not k.startswith("model.")}

    def _load_common(self, state: dict[str, Any]) -> None:
        self.scheduler.load_state_dict(state["scheduler"])
        sampler = getattr(self.rb, "sampler", None)
        if sampler is not None and state.get("sampler") is not None:
            sampler.load_state_dict(state["sampler"])
        for k, m in self.extra_state.items():
            if k in state.get("extra", {}):
                m.load_state_dict(state["extra"][k])
        rng = state["rng"]
        torch.set_rng_state(rng["torch"])
        np.random.set_state(_numpy_rng_from_tensors(rng["numpy"]))
        random.setstate(_as_tuples(rng["python"]))
        if rng.get("cuda") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(rng["cuda"])
        self.step = int(state["step"])
        self.skipped_steps = int(state.get("skipped_steps", 0))

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a checkpoint's state; for a sharded one (``"sharded_checkpoint"`` set) a collective."""
        sharded = state.get("sharded_checkpoint")
        need = _SHARDED_STATE_KEYS if sharded else _STATE_KEYS
        missing = [k for k in need if k not in state]
        if missing:
            raise KeyError(f"not a trainer checkpoint: it lacks {missing} (has {sorted(state)})")
        if sharded:
            if self.parallel != "fsdp":
                raise ValueError(f"{sharded} is a sharded (FSDP) checkpoint; resume it with train.parallel=fsdp")
            from torch.distributed.checkpoint.state_dict import set_model_state_dict, set_optimizer_state_dict

            from nowwam.training.checkpoint_sharded import load_sharded

            tensors = load_sharded(self._sharded_tensors(), sharded)
            set_model_state_dict(self.model, tensors["model"])
            set_optimizer_state_dict(self.model, self.optimizer, tensors["optim"])
            if self.ema is not None and "ema" in tensors:
                self.ema.load_state_dict(tensors["ema"])
            self.loss.load_state_dict({**self.loss.state_dict(), **state.get("loss_rest", {})})
        else:
            if self.parallel == "fsdp":
                raise ValueError("a single-file checkpoint cannot be resumed with train.parallel=fsdp")
            self.loss.load_state_dict(state["loss"])
            self.optimizer.load_state_dict(state["optimizer"])
            if self.ema is not None and state.get("ema") is not None:
                self.ema.load_state_dict(state["ema"])
        self._load_common(state)

    def save(self) -> Path | None:
        """Atomically write ``out_dir/checkpoints/step_<N>.pt`` (rank 0), or with FSDP the sharded ``step_<N>.dcp/``.

        With ``train.parallel="fsdp"`` this is a collective (every rank calls
        it, as :meth:`train` does) and every rank returns the folder.

        Raises:
            NonFiniteError: the weights, EMA or optimiser state hold NaN/inf
                (nothing is written, older checkpoints are kept).
        """
        if self.parallel == "fsdp":
            return self._save_sharded()
        if self.rank != 0:
            return None
        state = self.state_dict()
        bad = nonfinite_entries({k: state[k] for k in ("loss", "ema", "optimizer")})
        if bad:
            raise NonFiniteError(f"refusing to write the step-{self.step} checkpoint: non-finite values in "
                                 f"{', '.join(bad)}; the older checkpoints in {self.out_dir / 'checkpoints'} are kept")
        return save_checkpoint(state, self.out_dir / "checkpoints", self.step, self.cfg.train.keep_last)

    def _save_sharded(self) -> Path:
        from nowwam.training.checkpoint_sharded import SHARDED_SUFFIX, save_sharded
        from nowwam.training.fsdp import local

        directory = self.out_dir / "checkpoints"
        if self._saved_step == self.step:  # e.g. train() saved the last step and the caller saves again
            return directory / f"step_{self.step:08d}{SHARDED_SUFFIX}"
        tensors = self._sharded_tensors()
        bad = nonfinite_entries({"model": {k: local(v) for k, v in tensors["model"].items()},
                                 "ema": {k: local(v) for k, v in tensors.get("ema", {}).items()},
                                 "optimizer": {k: {n: local(t) if isinstance(t, torch.Tensor) else t
                                                   for n, t in v.items()} if isinstance(v, dict) else v
                                               for k, v in tensors["optim"]["state"].items()}})
        flag = torch.tensor([float(bool(bad))], device=self._collective_device)
        dist.all_reduce(flag)  # every rank refuses together, or none does
        if float(flag) > 0:
            raise NonFiniteError(f"refusing to write the step-{self.step} checkpoint: non-finite values "
                                 f"({', '.join(bad) or 'on another rank'}); the older checkpoints in {directory} "
                                 "are kept")
        state = {**self._common_state(), "loss_rest": self._loss_rest(), "format": "nowwam-fsdp"}
        path = save_sharded(tensors, state, directory, self.step)
        if self.rank == 0:
            rotate_checkpoints(directory, self.cfg.train.keep_last, keep=path)
        dist.barrier()
        self._saved_step = self.step
        return path

    def start(self) -> None:
        """Prepare ``out_dir`` once, before anything is written in it (``train()`` calls it).

        Checks it is writable, removes temp files of a killed checkpoint write,
        refuses a fresh run in a used folder (or moves the old run aside, by
        ``train.used_out_dir``) and, with ``train.resume``, resumes.
        """
        if self._lock is None:  # the run folder is this run's alone, until train() ends or close()
            self._lock = on_main_rank(lambda: lock_run_dir(self.out_dir))
        if self._started:
            return
        tc = self.cfg.train
        on_main_rank(lambda: prepare_run_dir(self.out_dir, resume=tc.resume, used_out_dir=tc.used_out_dir))
        if tc.resume:
            self.maybe_resume()
        if self.rank == 0:  # drop rows logged after the checkpoint we start from (all of them when fresh)
            self.metrics_log.truncate_after(self.step)
        self._started = True

    def _find_checkpoint(self) -> tuple[Path, dict[str, Any]] | None:
        def check(state):
            check_resume_state(state, sampler=getattr(self.rb, "sampler", None))

        if self.parallel != "fsdp":
            return latest_valid_checkpoint(self.out_dir / "checkpoints", quarantine=self.rank == 0, check=check)
        # FSDP: rank 0 verifies (and quarantines) alone, then every rank reads the chosen checkpoint's small state
        found = latest_valid_checkpoint(self.out_dir / "checkpoints", check=check) if self.rank == 0 else None
        box = [str(found[0]) if found is not None else None]
        dist.broadcast_object_list(box, src=0)  # a path string, between this run's own processes
        if box[0] is None:
            return None
        if self.rank == 0:
            return found
        path = Path(box[0])
        return path, read_checkpoint_state(path, verify=False)

    def maybe_resume(self) -> bool:
        """Load the newest valid checkpoint in ``out_dir`` if there is one.

        A corrupt newest checkpoint is skipped with a warning naming it. The
        stored config is compared with this trainer's: a difference in a field
        that changes the model, objective or data raises
        :class:`ResumeConfigError` listing it; other differences (step budget,
        cadences, logging) are allowed and reported.
        """
        found = self._find_checkpoint()
        if found is None:
            return False
        path, state = found
        if not isinstance(state.get("config"), dict):
            raise KeyError(f"{path} holds no 'config': not a checkpoint written by nowwam's Trainer")
        fatal, harmless = resume_conflicts(state["config"], self.cfg.to_dict())
        stored_data = state.get("data_identity") or {}
        for key in sorted(set(stored_data) | set(self.data_identity)):
            old, new = stored_data.get(key), self.data_identity.get(key)
            if _plain(old) != _plain(new):
                fatal.append(f"data {key}: {old!r} -> {new!r}")
        if fatal:
            raise ResumeConfigError(
                f"cannot resume from {path}: it was trained with another config (stored -> requested):\n  "
                + "\n  ".join(fatal)
                + "\nthese fields change the model, objective or data. Use another --out / train.out_dir, or "
                "train.resume=false train.used_out_dir=move_aside to move the old run aside."
            )
        if harmless and self.rank == 0:
            warnings.warn(f"resuming {path} with changed settings: {'; '.join(harmless)}", RuntimeWarning,
                          stacklevel=2)
        self.load_state_dict(state)
        if self.parallel == "fsdp":
            self._saved_step = self.step
        return True

    @property
    def eval_model(self) -> nn.Module:
        """The weights to evaluate: the EMA copy when enabled.

        With ``train.parallel="fsdp"``: rank 0's unsharded copy as of the
        last :meth:`gather_eval_model` (``train()`` gathers at its end).
        """
        if self.parallel == "fsdp":
            if self._eval_copy is None:
                raise RuntimeError("with train.parallel=fsdp the weights are sharded: call "
                                   "trainer.gather_eval_model() on every rank first (train() does at its end); "
                                   "the unsharded copy lives on rank 0")
            return self._eval_copy
        return self.ema.module if self.ema is not None else self.model

    def gather_eval_model(self) -> nn.Module | None:
        """FSDP: assemble the full EMA (or live) weights into rank 0's unsharded copy; a collective.

        Returns the copy on rank 0 (on the training device) and None on the
        other ranks; without FSDP returns :attr:`eval_model`.
        """
        if self.parallel != "fsdp":
            return self.eval_model
        from nowwam.training.fsdp import gather_full_state

        if self.ema is not None:
            source = {n: t for n, t in self.ema.state.items()}
        else:
            source = dict(itertools.chain(self.model.named_parameters(), self.model.named_buffers()))
        full = gather_full_state(source)
        if self.rank != 0:
            return None
        model = self._eval_template
        with torch.no_grad():
            for name, t in itertools.chain(model.named_parameters(), model.named_buffers()):
                if name in full:
                    t.copy_(full[name])
        self._eval_copy = model.to(self.device)
        return self._eval_copy

    # -- one optimisation step -------------------------------------------------------
    def local_batch(self) -> TensorDictBase:
        """This rank's rows of step ``self.step``'s global batch, transformed and noised (advances the sampler).

        The global batch is a pure function of ``(seed, step)``. Inside a
        :func:`~nowwam.batch_slice.batch_slice` the sampler reads only this
        rank's rows and every random draw is made for the global batch and
        sliced, so the ranks' slices put together equal the one-process batch,
        while reading, transforms (augmentation, VAE encode) and noising run on
        the slice only. A sampler that ignores the slice (any other than
        :class:`~nowwam.training.EpochShuffleSampler`) returns the global
        batch; then it is built whole and sliced here, as before.
        """
        size = self.cfg.train.batch_size
        rows = size // self.world_size
        lo = self.rank * rows
        scope = batch_slice(lo, lo + rows, size) if self.world_size > 1 else contextlib.nullcontext()
        with scope:
            batch = self.rb.sample(size)
            if batch.shape[0] not in (rows, size):
                raise RuntimeError(f"the replay buffer returned {batch.shape[0]} rows for a global batch of {size} "
                                   f"(this rank's slice: {rows})")
            if self.batch_transform is not None:
                batch = self.batch_transform(batch)
            # noise drawn for the global batch from a (seed, step) generator: identical on every rank and
            # across resumes; inside the slice each rank keeps its rows' draws
            gen = torch.Generator().manual_seed(self.cfg.train.seed * 1_000_003 + self.step)
            for noiser in (self.loss.visual_noiser, self.loss.action_noiser):
                noiser.generator = gen
            if not self.loss.apply_noiser:
                batch = self.loss.action_noiser(self.loss.visual_noiser(batch))
        if batch.shape[0] != rows:  # the sampler returned the global batch
            batch = batch[lo : lo + rows]
        return batch

    def train_step(self) -> dict[str, float]:
        tc = self.cfg.train
        shard = self.local_batch().to(self.device)
        local = shard.shape[0]
        micro = local // tc.grad_accum
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        totals: dict[str, float] = {}
        use_bf16 = tc.bf16 and self.device.type == "cuda"
        for i in range(tc.grad_accum):
            part = shard[i * micro : (i + 1) * micro]
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_bf16):
                out = self.loss(part)
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
            (total / tc.grad_accum).backward()
            for k, v in out.items():
                totals[k] = totals.get(k, 0.0) + float(v.detach()) / tc.grad_accum
        if self.world_size > 1:
            self._average_gradients(totals)
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.optim.grad_clip)
        if hasattr(grad_norm, "full_tensor"):  # FSDP: a DTensor norm over all shards
            grad_norm = grad_norm.full_tensor()
        lr = self.optimizer.param_groups[0]["lr"]  # the rate this step used
        totals["loss"] = sum(v for k, v in totals.items() if k.startswith("loss_"))
        totals["grad_norm"] = float(grad_norm)
        totals["lr"] = lr
        finite = math.isfinite(totals["loss"]) and math.isfinite(totals["grad_norm"])
        if finite:
            self.optimizer.step()
            if self.ema is not None:
                self.ema.update_parameters(self.model)
            self._skips_in_a_row = 0
        else:
            self._on_nonfinite(totals)
        self.scheduler.step()
        self.step += 1
        totals["skipped_steps"] = float(self.skipped_steps)
        return totals

    def _on_nonfinite(self, totals: dict[str, float]) -> None:
        """Stop (default) or skip the update of a step whose loss or gradient norm is NaN/inf."""
        tc = self.cfg.train
        self.optimizer.zero_grad(set_to_none=True)
        terms = ", ".join(f"{k}={v:.4g}" for k, v in totals.items() if k.startswith("loss") or k == "grad_norm")
        where = f"step {self.step + 1}: {terms}"
        if tc.nonfinite == "skip":
            self.skipped_steps += 1
            self._skips_in_a_row += 1
            if self._skips_in_a_row <= tc.max_nonfinite_skips:
                warnings.warn(f"skipped the update of {where} ({self.skipped_steps} skipped so far)", RuntimeWarning,
                              stacklevel=3)
                return
            where += f" ({self._skips_in_a_row} non-finite steps in a row > train.max_nonfinite_skips)"
        raise NonFiniteError(
            f"non-finite training loss or gradient norm at {where}. Nothing was updated and no checkpoint is "
            f"written; the last good one is in {self.out_dir / 'checkpoints'}. Lower optim.lr, check the data, "
            "or set train.nonfinite=skip to skip such steps."
        )

    def _average_gradients(self, totals: dict[str, float]) -> None:
        # FSDP has reduce-scattered (averaged) the gradient shards in backward; DDP: a plain all-reduce,
        # every rank holds every gradient (zeros if unused)
        for p in self.model.parameters() if self.parallel == "ddp" else ():
            if p.requires_grad:
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                dist.all_reduce(p.grad)
                p.grad /= self.world_size
        stats = torch.tensor(list(totals.values()), dtype=torch.float64, device=self._collective_device)
        dist.all_reduce(stats)
        for k, v in zip(list(totals), (stats / self.world_size).cpu().tolist()):
            totals[k] = v

    # -- loop ---------------------------------------------------------------------------
    def train(self) -> list[dict[str, float]]:
        """Run until ``train.steps``; returns the per-step metrics of this call."""
        try:
            return self._train()
        finally:
            self.close()

    def close(self) -> None:
        """Release the run folder (``train()`` does when it ends); a later ``start()`` or ``train()`` takes it again."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def _train(self) -> list[dict[str, float]]:
        tc = self.cfg.train
        self.start()
        # in a log file (no TTY) refresh rarely instead of writing a line per step
        interactive = sys.stderr.isatty()
        bar = tqdm(total=tc.steps, initial=self.step, disable=self.rank != 0, desc="train", dynamic_ncols=True,
                   mininterval=0.1 if interactive else 30.0)
        t0, n0 = time.perf_counter(), self.step
        run: list[dict[str, float]] = []
        while self.step < tc.steps:
            metrics = self.train_step()
            metrics["step"] = self.step
            run.append(metrics)
            self.history.append(metrics)
            if self.rank == 0:
                self.metrics_log.append(metrics)
            rate = (self.step - n0) * tc.batch_size / max(time.perf_counter() - t0, 1e-9)
            bar.update(1)
            bar.set_postfix(loss=f"{metrics['loss']:.4f}", lr=f"{metrics['lr']:.2e}", samples_s=f"{rate:.1f}",
                            refresh=False)
            if self.logger is not None and (self.step % tc.log_every == 0 or self.step == tc.steps):
                for k, v in metrics.items():
                    if k != "step":
                        self.logger.log_scalar(f"train/{k}", v, step=self.step)
            if tc.ckpt_every and (self.step % tc.ckpt_every == 0 or self.step == tc.steps):
                self.save()
            if self.eval_fn is not None and tc.eval_every and self.step % tc.eval_every == 0:
                self._evaluate()
        bar.close()
        if self.parallel == "fsdp":  # so that eval_model works on rank 0 after train(), as with DDP
            self.gather_eval_model()
        return run

    def _evaluate(self) -> None:
        if self.parallel == "fsdp":
            model = self.gather_eval_model()  # every rank takes part in the gather
            if self.rank != 0:
                dist.barrier()
                return
        elif self.rank != 0:
            return
        else:
            model = self.eval_model
        was_training = model.training
        model.eval()
        try:
            results = self.eval_fn(model, self.step) or {}
        finally:
            model.train(was_training)
            if self.parallel == "fsdp":
                dist.barrier()  # the other ranks wait for rank 0's evaluation
        if self.logger is not None:
            for k, v in results.items():
                self.logger.log_scalar(f"eval/{k}", float(v), step=self.step)


def _numpy_rng_to_tensors(state: tuple) -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = state
    return {"name": name, "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def _numpy_rng_from_tensors(state: dict[str, Any] | tuple) -> tuple:
    if isinstance(state, tuple):  # checkpoints written before the RNG states were stored as tensors
        return state
    keys = state["keys"].numpy().astype(np.uint32)
    return state["name"], keys, state["pos"], state["has_gauss"], state["cached_gaussian"]


def _plain(x: Any) -> Any:
    """Tuples as lists, so a value compares equal to itself after a save/load round trip."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    return [_plain(v) for v in x] if isinstance(x, (list, tuple)) else x


def _as_tuples(x: Any) -> Any:
    return tuple(_as_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x
