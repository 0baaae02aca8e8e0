"""A small, replaceable trainer: replay buffer -> noisers -> NowWAMLoss -> AdamW.

Every piece is a plain object the user can swap: the replay buffer (any TorchRL
buffer whose ``sample()`` returns a TensorDict batch), the loss (any
``LossModule`` returning ``loss_*`` terms), the logger (any TorchRL logger, fed
by the run's :class:`~nowwam.training.metrics_log.MetricsSink`) and the
evaluation hook (any callable).

Randomness is a pure function of ``(seed, step)``: the batch comes from an
:class:`~nowwam.training.EpochShuffleSampler` and the visual/action noise from
the loss's own generator, re-seeded per step. This makes resume exact and lets
``torchrun`` processes agree on one global batch and its noise while each rank
reads, transforms and noises only its own slice (:mod:`nowwam.batch_slice`).
How the state is laid out across processes (``train.parallel``: replicated,
or sharded with FSDP2) is the strategy's business
(:mod:`nowwam.training.parallel`), so this loop reads the same in every mode.
See ``docs/distributed.md``.
"""
from __future__ import annotations

import contextlib
import logging
import math
import signal
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from torch import nn

from nowwam.batch_slice import batch_slice
from nowwam.progress import shown
from nowwam.progress_bar import progress_bar
from nowwam.training.config import ExperimentConfig
from nowwam.training.errors import NonFiniteError, ResumeConfigError
from nowwam.training.lr_schedule import lr_lambda
from nowwam.training.metrics_log import MetricsSink
from nowwam.training.parallel import make_parallel
from nowwam.training.run_state import RunStateMixin
from nowwam.training.stop_signals import StopRequest, TrainingInterrupted, stop_on_signals

__all__ = ["Trainer", "lr_lambda", "backbone_lr_groups", "NonFiniteError", "ResumeConfigError",
           "TrainingInterrupted"]

_log = logging.getLogger(__name__)

#: module names that wrappers (DDP, torch.compile, FSDP) put in front of the model's own parameter names
_WRAPPER_NAMES = frozenset({"module", "_orig_mod", "_fsdp_wrapped_module", "_checkpoint_wrapped_module"})


def backbone_lr_groups(model: nn.Module, lr: float, backbone_scale: float = 1.0) -> list:
    """The optimiser's parameters: one list, or two groups when the backbone gets ``backbone_scale * lr``.

    The first group is everything but the backbone (the action expert and head), so
    the ``lr`` the trainer logs is the expert's.

    Examples:
        >>> net = nn.ModuleDict({"backbone": nn.Linear(2, 2), "expert": nn.Linear(2, 1)})
        >>> [g["lr"] for g in backbone_lr_groups(net, 1e-3, 0.1)]
        [0.001, 0.0001]
        >>> len(backbone_lr_groups(net, 1e-3))
        4
    """
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    if backbone_scale == 1.0:
        return [p for _, p in named]

    def in_backbone(name: str) -> bool:
        parts = [x for x in name.split(".") if x not in _WRAPPER_NAMES]
        return bool(parts) and parts[0] == "backbone"

    backbone = [p for n, p in named if in_backbone(n)]
    rest = [p for n, p in named if not in_backbone(n)]
    if not backbone or not rest:
        raise ValueError(f"optim.backbone_lr_scale={backbone_scale}: the model has "
                         f"{'no backbone' if not backbone else 'only backbone'} parameters (names: "
                         f"{[n for n, _ in named[:3]]}...); a separate backbone rate needs both")
    return [{"params": rest, "lr": lr}, {"params": backbone, "lr": lr * backbone_scale}]


class Trainer(RunStateMixin):
    """Train a NowWAM objective.

    Args:
        loss: the objective (``NowWAMLoss``); its ``model`` is optimised. The
            trainer gives it a generator (``loss.set_generator``) and re-seeds
            it at every step.
        replay_buffer: ``sample(global_batch_size)`` yields the global batch;
            give it an :class:`EpochShuffleSampler` for exact resume and for
            per-rank reads (with another sampler every rank reads the whole
            global batch and keeps its slice).
        cfg: the experiment config (``optim`` and ``train`` sections are used).
        logger: optional TorchRL logger (``CSVLogger``, ``TensorboardLogger``,
            ``WandbLogger``); rank 0 logs, through :attr:`metrics`.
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
        tc, oc = cfg.check().train, cfg.optim
        self.parallel = tc.parallel
        #: where the state lives across processes (see nowwam.training.parallel)
        self.strategy = make_parallel(tc.parallel, tc.device)
        self.rank, self.world_size, self.device = self.strategy.rank, self.strategy.world_size, self.strategy.device
        if tc.batch_size % (self.world_size * tc.grad_accum):
            raise ValueError(
                f"train.batch_size={tc.batch_size} must be divisible by world_size ({self.world_size}) x "
                f"grad_accum ({tc.grad_accum})."
            )
        self.loss = self.strategy.setup(loss)
        self.model = self.loss.model
        self._noise = torch.Generator()  # the loss's noise, re-seeded per (seed, step) in local_batch
        if hasattr(self.loss, "set_generator"):
            self.loss.set_generator(self._noise)
        self.rb = replay_buffer
        self.eval_fn = eval_fn
        self.batch_transform = batch_transform
        self.extra_state = extra_state or {}
        self.data_identity = dict(data_identity or {})
        params = backbone_lr_groups(self.model, oc.lr, oc.backbone_lr_scale)
        self.optimizer = torch.optim.AdamW(params, lr=oc.lr, betas=tuple(oc.betas), weight_decay=oc.weight_decay)
        self.strategy.attach(self.optimizer)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lr_lambda(oc.warmup_steps, tc.steps, oc.schedule, oc.min_lr_ratio, oc.warmup_offset))
        self.ema = self.strategy.make_ema(oc.ema_decay)
        self.step = 0
        self.skipped_steps = 0  # non-finite steps skipped (train.nonfinite="skip"), over the whole run
        self._skips_in_a_row = 0
        self._stop = StopRequest()  # a SIGTERM / SIGINT received while train() runs (stop_signals.py)
        self._stop_agreed = False  # every rank saw a stop request in this step's all-reduce
        self._started = False
        self._lock = None  # the run folder's lock (held by rank 0), taken by start()
        self._locked = False  # start() has taken it (on every rank: the taking is a collective)
        self.out_dir = Path(tc.out_dir)
        #: every step's metrics and every evaluation of the run, across resumes, once (rank 0 writes)
        self.metrics = MetricsSink(self.out_dir, logger=logger, log_every=tc.log_every, enabled=self.rank == 0)

    # -- the weights to evaluate --------------------------------------------------------------------
    @property
    def eval_model(self) -> nn.Module:
        """The weights to evaluate: the EMA copy when enabled (sharded: rank 0's copy, :meth:`gather_eval_model`)."""
        return self.strategy.eval_model

    def gather_eval_model(self) -> nn.Module | None:
        """The full EMA (or live) weights on rank 0, None on the others; a collective when sharded."""
        return self.strategy.gather_eval_model()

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
            # the loss's noise: drawn for the global batch from a (seed, step) generator, identical on every rank
            # and across resumes; inside the slice each rank keeps its rows' draws
            self._noise.manual_seed(self.cfg.train.seed * 1_000_003 + self.step)
            if not self.loss.apply_noiser:
                batch = self.loss.action_noiser(self.loss.visual_noiser(batch))
        if batch.shape[0] != rows:  # the sampler returned the global batch
            batch = batch[lo : lo + rows]
        return batch

    def train_step(self) -> dict[str, float]:
        """One optimisation step on this step's global batch (its micro-batches accumulated); returns its metrics."""
        tc = self.cfg.train
        shard = self.local_batch().to(self.device)
        micro = shard.shape[0] // tc.grad_accum
        self.model.train()
        self.optimizer.zero_grad(set_to_none=True)
        totals: dict[str, float] = {}
        use_bf16 = tc.bf16 and self.device.type == "cuda"
        for i in range(tc.grad_accum):
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_bf16):
                out = self.loss(shard[i * micro : (i + 1) * micro])
            total = sum(v for k, v in out.items() if k.startswith("loss_"))
            (total / tc.grad_accum).backward()
            for k, v in out.items():
                totals[k] = totals.get(k, 0.0) + float(v.detach()) / tc.grad_accum
        # every rank learns whether any rank got a stop signal, in the all-reduce the step makes anyway,
        # so that all of them save the same step and stop together
        totals["stop_signal"] = float(self._stop.signum)
        self.strategy.average(totals)
        # the ranks stop on what they agreed here, never on a flag one of them set after it: a signal
        # that lands during a save or an evaluation is agreed at the next step, so no rank saves alone
        self._stop_agreed = bool(totals.pop("stop_signal"))
        if self._stop_agreed and not self._stop.requested:
            self._stop.signum = int(signal.SIGTERM)  # another rank's signal (a mean of signal numbers names none)
        grad_norm = self.strategy.clip_gradients(self.cfg.optim.grad_clip)
        totals["loss"] = sum(v for k, v in totals.items() if k.startswith("loss_"))
        totals["grad_norm"] = grad_norm
        totals["lr"] = self.optimizer.param_groups[0]["lr"]  # the rate this step used
        if math.isfinite(totals["loss"]) and math.isfinite(totals["grad_norm"]):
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

    # -- loop ---------------------------------------------------------------------------
    def train(self) -> list[dict[str, float]]:
        """Run until ``train.steps``; returns the per-step metrics of this call (:attr:`metrics` holds the run's).

        SIGTERM and SIGINT (a scheduler's pre-emption, Ctrl-C) stop the run at the next step boundary:
        a checkpoint of that step is written, then :class:`TrainingInterrupted` is raised (a
        ``SystemExit`` with code ``128 + signal``: 143 for SIGTERM, 130 for SIGINT). Rerunning with
        ``train.resume`` (the default) goes on from that step. The handlers are set only while this
        call runs, only in the main thread, and the previous ones are put back after.

        Raises:
            TrainingInterrupted: a stop signal arrived; the checkpoint it names holds the last step.
        """
        try:
            with stop_on_signals() as self._stop:
                return self._train()
        finally:
            self._stop, self._stop_agreed = StopRequest(), False
            self.close()

    def _train(self) -> list[dict[str, float]]:
        tc = self.cfg.train
        self.start()
        # a bar on a terminal; in a log file (no TTY) a plain line every 30 s or 10 % of the steps
        bar = progress_bar(total=tc.steps, initial=self.step, disable=self.rank != 0, desc="train", unit="step",
                           dynamic_ncols=True, mininterval=0.1)
        t0, n0 = time.perf_counter(), self.step
        run: list[dict[str, float]] = []
        while self.step < tc.steps:
            metrics = self.train_step()
            metrics["step"] = self.step
            run.append(metrics)
            self.metrics.log_train(metrics, final=self.step == tc.steps)
            rate = (self.step - n0) * tc.batch_size / max(time.perf_counter() - t0, 1e-9)
            bar.update(1)
            bar.set_postfix(loss=f"{metrics['loss']:.4f}", lr=f"{metrics['lr']:.2e}", samples_s=f"{rate:.1f}",
                            refresh=False)
            saved = None
            if tc.ckpt_every and (self.step % tc.ckpt_every == 0 or self.step == tc.steps):
                saved = self.save()
            if self.eval_fn is not None and tc.eval_every and self.step % tc.eval_every == 0:
                self._evaluate()
            if self._stop_agreed and self.step < tc.steps:
                bar.close()
                self._stop_at_boundary(saved if saved is not None else self.save())
        bar.close()
        self.strategy.finish()  # e.g. gathers sharded weights, so that eval_model works after train()
        return run

    def _stop_at_boundary(self, checkpoint: Path | None) -> None:
        """Report this step's ``checkpoint`` (just written) and raise :class:`TrainingInterrupted`."""
        stop = TrainingInterrupted(self._stop.signum, self.step, checkpoint)
        if self.rank == 0:
            with shown(_log, stream=sys.stderr):
                _log.info("%s", stop)
        raise stop

    def _evaluate(self) -> None:
        results = self.strategy.evaluate(self.eval_fn, self.step)  # every rank takes part; rank 0 evaluates
        if results is not None:
            self.metrics.log_eval(self.step, results)
