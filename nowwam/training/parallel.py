"""Where the training state lives across processes: replicated (one process, DDP) or sharded (FSDP2).

The trainer's loop (:mod:`nowwam.training.trainer`) is the same in every
mode; what differs is behind one strategy object, chosen by
``train.parallel`` (:func:`make_parallel`), in the spirit of TorchRL's
learner split (a local learner, a sharded one):

================================  ==============================  ====================================
                                  :class:`Replicated`             :class:`Sharded`
================================  ==============================  ====================================
weights, optimiser state, EMA     whole on every rank             each rank its shards (FSDP2,
                                                                  :mod:`nowwam.training.fsdp`)
gradient averaging                all-reduce (DDP; none alone)    reduce-scatter in backward
checkpoint                        ``step_<N>.pt`` (rank 0)        ``step_<N>.dcp/`` (every rank,
                                                                  :mod:`~nowwam.training.checkpoint_sharded`)
weights to evaluate               the EMA (or live) module        rank 0's gathered unsharded copy
================================  ==============================  ====================================

Every method that is a collective in one mode is called on every rank in
both, so the loop needs no rank or mode test to stay in step.
"""
from __future__ import annotations

import copy
import itertools
import os
from pathlib import Path
from typing import Any, Callable

import torch
import torch.distributed as dist
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

from nowwam.training.checkpoint import (
    latest_valid_checkpoint,
    nonfinite_entries,
    read_checkpoint_state,
    rotate_checkpoints,
    save_checkpoint,
)
from nowwam.training.errors import NonFiniteError

__all__ = ["PARALLEL_MODES", "Replicated", "Sharded", "make_parallel", "dist_info"]

#: ``train.parallel`` values: replicated weights with all-reduced gradients, or FSDP2-sharded state
PARALLEL_MODES = ("ddp", "fsdp")

EvalFn = Callable[[nn.Module, int], "dict[str, float] | None"]


def dist_info() -> tuple[int, int]:
    """``(rank, world_size)`` of the process group, or of the ``torchrun`` environment before it exists."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def make_parallel(parallel: str, device: str = "auto") -> "Replicated":
    """The strategy for ``train.parallel`` (``"ddp"`` or ``"fsdp"``); starts the process group when needed.

    Args:
        parallel: ``"ddp"`` (replicated; one process is its world of one) or ``"fsdp"``.
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``...; with
            several CUDA processes each takes ``cuda:<LOCAL_RANK>``.

    Examples:
        >>> strategy = make_parallel("ddp", "cpu")
        >>> type(strategy).__name__, strategy.world_size, strategy.device
        ('Replicated', 1, device(type='cpu'))
    """
    rank, world_size = dist_info()
    if parallel not in PARALLEL_MODES:
        raise ValueError(f"train.parallel must be one of {PARALLEL_MODES}, got {parallel!r}")
    if parallel == "fsdp" and not dist.is_initialized() and "MASTER_ADDR" not in os.environ:
        raise ValueError("train.parallel=fsdp needs a process group: launch with torchrun (e.g. "
                         "`torchrun --nproc_per_node=2 train.py ...`, also for one process) or call "
                         "torch.distributed.init_process_group first.")
    if (world_size > 1 or parallel == "fsdp") and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
        rank, world_size = dist_info()
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and world_size > 1:
        device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
    dev = torch.device(device)
    if dev.type == "cuda" and dev.index is not None:
        torch.cuda.set_device(dev)  # NCCL collectives and FSDP's default mesh use the current device
    return (Sharded if parallel == "fsdp" else Replicated)(rank, world_size, dev)


class Replicated:
    """Every rank holds the whole state; gradients and metrics are averaged by all-reduce (DDP).

    With one process (no process group) it is plain single-device training.

    Args:
        rank, world_size: this process's place in the group.
        device: the training device.
    """

    def __init__(self, rank: int, world_size: int, device: torch.device) -> None:
        self.rank, self.world_size, self.device = rank, world_size, device
        self.loss: nn.Module | None = None
        self.model: nn.Module | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.ema: Any = None

    # -- set-up ------------------------------------------------------------------------------------
    def setup(self, loss: nn.Module) -> nn.Module:
        """Put the objective (and so its ``model``) on the training device; returns it."""
        self.loss = loss.to(self.device)
        self.model = loss.model
        return self.loss

    def make_ema(self, decay: float | None) -> Any:
        """The EMA of the model's weights (None without ``decay``)."""
        if decay is not None:
            self.ema = AveragedModel(self.model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)
        return self.ema

    def attach(self, optimizer: torch.optim.Optimizer) -> None:
        """The optimiser over the (possibly sharded) parameters, for save and load."""
        self.optimizer = optimizer

    @property
    def collective_device(self) -> torch.device:
        """Where small tensors for collectives live: NCCL only reduces CUDA tensors."""
        return self.device if dist.is_initialized() and dist.get_backend() == "nccl" else torch.device("cpu")

    # -- one step ------------------------------------------------------------------------------------
    def average(self, totals: dict[str, float]) -> None:
        """Average the gradients and the step's metrics (in place) over the ranks."""
        if self.world_size == 1:
            return
        for p in self._replicated_parameters():  # every rank holds every gradient (zeros if unused)
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            dist.all_reduce(p.grad)
            p.grad /= self.world_size
        stats = torch.tensor(list(totals.values()), dtype=torch.float64, device=self.collective_device)
        dist.all_reduce(stats)
        for k, v in zip(list(totals), (stats / self.world_size).cpu().tolist()):
            totals[k] = v

    def _replicated_parameters(self):
        return (p for p in self.model.parameters() if p.requires_grad)

    def clip_gradients(self, max_norm: float) -> float:
        """Clip the gradient norm over the whole model; returns it (before clipping)."""
        norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), max_norm)
        return float(norm.full_tensor() if hasattr(norm, "full_tensor") else norm)  # a DTensor when sharded

    # -- checkpoints ---------------------------------------------------------------------------------------
    def state_dict(self, common: dict[str, Any]) -> dict[str, Any]:
        """The whole state in one dict: ``common`` (the trainer's part) plus loss, optimiser and EMA."""
        return {
            **common,
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
        }

    def save(self, common: dict[str, Any], directory: Path, step: int, keep_last: int) -> Path | None:
        """Rank 0 writes ``directory/step_<N>.pt`` atomically (the others return None).

        Raises:
            NonFiniteError: the weights, EMA or optimiser state hold NaN/inf.
        """
        if self.rank != 0:
            return None
        state = self.state_dict(common)
        bad = nonfinite_entries({k: state[k] for k in ("loss", "ema", "optimizer")})
        if bad:
            raise NonFiniteError(f"refusing to write the step-{step} checkpoint: non-finite values in "
                                 f"{', '.join(bad)}; the older checkpoints in {directory} are kept")
        return save_checkpoint(state, directory, step, keep_last)

    def find_checkpoint(self, directory: Path,
                        check: Callable[[dict[str, Any]], None]) -> tuple[Path, dict[str, Any]] | None:
        """The newest valid checkpoint; every rank reads it, rank 0 quarantines broken ones."""
        return latest_valid_checkpoint(directory, quarantine=self.rank == 0, check=check)

    def load(self, state: dict[str, Any]) -> None:
        """Restore the loss, optimiser and EMA parts of a single-file checkpoint's state."""
        if state.get("sharded_checkpoint"):
            raise ValueError(f"{state['sharded_checkpoint']} is a sharded (FSDP) checkpoint; resume it with "
                             "train.parallel=fsdp")
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.ema is not None and state.get("ema") is not None:
            self.ema.load_state_dict(state["ema"])

    def note_saved(self, step: int) -> None:
        """The run folder's newest checkpoint is of ``step`` (a resume); a save at that step may be skipped."""

    # -- evaluation ------------------------------------------------------------------------------------------
    @property
    def eval_model(self) -> nn.Module:
        """The weights to evaluate: the EMA copy when enabled."""
        return self.ema.module if self.ema is not None else self.model

    def gather_eval_model(self) -> nn.Module | None:
        """:attr:`eval_model` (nothing to gather: every rank holds the whole weights)."""
        return self.eval_model

    def evaluate(self, fn: EvalFn, step: int) -> dict[str, float] | None:
        """``fn(eval_model, step)`` on rank 0 in eval mode; None on the other ranks."""
        return _run_eval(fn, self.eval_model, step) if self.rank == 0 else None

    def finish(self) -> None:
        """At the end of ``train()``: nothing to do when replicated."""


class Sharded(Replicated):
    """FSDP2: each rank holds its shards of the weights, gradients, optimiser state and EMA.

    The gradients are reduce-scattered (averaged) in backward; checkpoints are
    ``step_<N>.dcp`` folders every rank writes its shards into; for
    evaluation rank 0 gathers the full EMA (or live) weights into an
    unsharded CPU copy of the model made before sharding.
    """

    def __init__(self, rank: int, world_size: int, device: torch.device) -> None:
        super().__init__(rank, world_size, device)
        self._eval_template: nn.Module | None = None  # rank 0's unsharded CPU copy, filled for evaluation
        self._eval_copy: nn.Module | None = None
        self._saved_step: int | None = None

    def setup(self, loss: nn.Module) -> nn.Module:
        from nowwam.training.fsdp import shard_nowwam  # noqa: PLC0415 - FSDP only when asked for

        if self.rank == 0:
            self._eval_template = copy.deepcopy(loss.model).cpu().requires_grad_(False)
        super().setup(loss)
        shard_nowwam(self.model, visual_loss=bool(getattr(loss, "visual_loss", True)))
        return self.loss

    def make_ema(self, decay: float | None) -> Any:
        from nowwam.training.fsdp import ShardedEMA  # noqa: PLC0415

        if decay is not None:
            self.ema = ShardedEMA(self.model, decay)  # each rank averages its own shards
        return self.ema

    def _replicated_parameters(self):
        return ()  # FSDP has reduce-scattered (averaged) the gradient shards in backward

    # -- checkpoints ------------------------------------------------------------------------------------
    def state_dict(self, common: dict[str, Any]) -> dict[str, Any]:
        raise RuntimeError("Trainer.state_dict: with train.parallel=fsdp the state is sharded; use save() "
                           "(a collective) or gather_eval_model()")

    def _tensors(self) -> dict[str, Any]:
        """What DCP saves and loads: this rank's shards of the weights, optimiser state and EMA."""
        from torch.distributed.checkpoint.state_dict import get_model_state_dict, get_optimizer_state_dict

        out = {"model": get_model_state_dict(self.model), "optim": get_optimizer_state_dict(self.model, self.optimizer)}
        if self.ema is not None:
            out["ema"] = self.ema.state_dict()
        return out

    def save(self, common: dict[str, Any], directory: Path, step: int, keep_last: int) -> Path:
        """Every rank writes its shards into ``directory/step_<N>.dcp`` (a collective); all return the folder."""
        from nowwam.training.checkpoint_sharded import SHARDED_SUFFIX, save_sharded
        from nowwam.training.fsdp import local

        if self._saved_step == step:  # e.g. train() saved the last step and the caller saves again
            return directory / f"step_{step:08d}{SHARDED_SUFFIX}"
        tensors = self._tensors()
        bad = nonfinite_entries({"model": {k: local(v) for k, v in tensors["model"].items()},
                                 "ema": {k: local(v) for k, v in tensors.get("ema", {}).items()},
                                 "optimizer": {k: {n: local(t) if isinstance(t, torch.Tensor) else t
                                                   for n, t in v.items()} if isinstance(v, dict) else v
                                               for k, v in tensors["optim"]["state"].items()}})
        flag = torch.tensor([float(bool(bad))], device=self.collective_device)
        dist.all_reduce(flag)  # every rank refuses together, or none does
        if float(flag) > 0:
            raise NonFiniteError(f"refusing to write the step-{step} checkpoint: non-finite values "
                                 f"({', '.join(bad) or 'on another rank'}); the older checkpoints in {directory} "
                                 "are kept")
        loss_rest = {k: v for k, v in self.loss.state_dict().items() if not k.startswith("model.")}
        path = save_sharded(tensors, {**common, "loss_rest": loss_rest, "format": "nowwam-fsdp"}, directory, step)
        if self.rank == 0:
            rotate_checkpoints(directory, keep_last, keep=path)
        dist.barrier()
        self._saved_step = step
        return path

    def find_checkpoint(self, directory: Path,
                        check: Callable[[dict[str, Any]], None]) -> tuple[Path, dict[str, Any]] | None:
        """Rank 0 verifies (and quarantines) alone, then every rank reads the chosen checkpoint's small state."""
        found = latest_valid_checkpoint(directory, check=check) if self.rank == 0 else None
        box = [str(found[0]) if found is not None else None]
        dist.broadcast_object_list(box, src=0)  # a path string, between this run's own processes
        if box[0] is None:
            return None
        if self.rank == 0:
            return found
        path = Path(box[0])
        return path, read_checkpoint_state(path, verify=False)

    def load(self, state: dict[str, Any]) -> None:
        """Load the DCP shards of a sharded checkpoint's state (a collective), and the loss's own state."""
        sharded = state.get("sharded_checkpoint")
        if not sharded:
            raise ValueError("a single-file checkpoint cannot be resumed with train.parallel=fsdp")
        from torch.distributed.checkpoint.state_dict import set_model_state_dict, set_optimizer_state_dict

        from nowwam.training.checkpoint_sharded import load_sharded

        tensors = load_sharded(self._tensors(), sharded)
        set_model_state_dict(self.model, tensors["model"])
        set_optimizer_state_dict(self.model, self.optimizer, tensors["optim"])
        if self.ema is not None and "ema" in tensors:
            self.ema.load_state_dict(tensors["ema"])
        self.loss.load_state_dict({**self.loss.state_dict(), **state.get("loss_rest", {})})

    def note_saved(self, step: int) -> None:
        self._saved_step = step

    # -- evaluation ---------------------------------------------------------------------------------------
    @property
    def eval_model(self) -> nn.Module:
        """Rank 0's unsharded copy as of the last :meth:`gather_eval_model` (``train()`` gathers at its end)."""
        if self._eval_copy is None:
            raise RuntimeError("with train.parallel=fsdp the weights are sharded: call "
                               "trainer.gather_eval_model() on every rank first (train() does at its end); "
                               "the unsharded copy lives on rank 0")
        return self._eval_copy

    def gather_eval_model(self) -> nn.Module | None:
        """Assemble the full EMA (or live) weights into rank 0's copy (a collective); None on the other ranks."""
        from nowwam.training.fsdp import gather_full_state

        if self.ema is not None:
            source = dict(self.ema.state.items())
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

    def evaluate(self, fn: EvalFn, step: int) -> dict[str, float] | None:
        """Gather (every rank), evaluate on rank 0 while the others wait at a barrier."""
        model = self.gather_eval_model()
        try:
            return _run_eval(fn, model, step) if self.rank == 0 else None
        finally:
            dist.barrier()  # the other ranks wait for rank 0's evaluation

    def finish(self) -> None:
        """Gather the weights, so that ``eval_model`` works on rank 0 after ``train()`` as when replicated."""
        self.gather_eval_model()


def _run_eval(fn: EvalFn, model: nn.Module, step: int) -> dict[str, float]:
    was_training = model.training
    model.eval()
    try:
        return fn(model, step) or {}
    finally:
        model.train(was_training)
