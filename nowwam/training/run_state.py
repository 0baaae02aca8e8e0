"""The trainer's state and its run folder: checkpoints, the folder lock, resume.

:class:`RunStateMixin` is the half of :class:`~nowwam.training.Trainer` that
is not the loop: what a checkpoint holds (the trainer's part; the strategy of
:mod:`nowwam.training.parallel` adds the weights, optimiser state and EMA in
its layout), taking and preparing the run folder, and resuming from its
newest valid checkpoint with the config compared.
"""
from __future__ import annotations

import logging
import sys
import warnings
from pathlib import Path
from typing import Any

from nowwam.progress import shown
from nowwam.training.config import resume_conflicts
from nowwam.training.errors import ResumeConfigError
from nowwam.training.resume_state import (
    SHARDED_STATE_KEYS,
    STATE_KEYS,
    check_resume_state,
    plain,
    rng_state,
    set_rng_state,
)
from nowwam.training.run_dir import lock_run_dir, on_main_rank, prepare_run_dir

__all__ = ["RunStateMixin"]

_log = logging.getLogger(__name__)


class RunStateMixin:
    """Checkpoint, lock and resume for a trainer.

    The trainer provides ``cfg``, ``strategy``, ``rb``, ``scheduler``,
    ``extra_state``, ``data_identity``, ``metrics``, ``out_dir``, ``rank``,
    ``step``, ``skipped_steps`` and the fields ``_started``, ``_locked`` and ``_lock``.
    """

    # -- checkpoints ---------------------------------------------------------------------------
    def _common_state(self) -> dict[str, Any]:
        """The trainer's own part of a checkpoint (the strategy adds the weights, optimiser and EMA)."""
        sampler = getattr(self.rb, "sampler", None)
        return {
            "step": self.step,
            "config": self.cfg.to_dict(),
            "scheduler": self.scheduler.state_dict(),
            "sampler": sampler.state_dict() if sampler is not None else None,
            "extra": {k: m.state_dict() for k, m in self.extra_state.items()},
            "skipped_steps": self.skipped_steps,
            "data_identity": self.data_identity,
            "rng": rng_state(),  # tensors and plain containers only: loadable with weights_only=True
        }

    def state_dict(self) -> dict[str, Any]:
        """The whole state in one dict (replicated training; a sharded state is saved by :meth:`save`)."""
        return self.strategy.state_dict(self._common_state())

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a checkpoint's state; for a sharded one (``"sharded_checkpoint"`` set) a collective."""
        need = SHARDED_STATE_KEYS if state.get("sharded_checkpoint") else STATE_KEYS
        missing = [k for k in need if k not in state]
        if missing:
            raise KeyError(f"not a trainer checkpoint: it lacks {missing} (has {sorted(state)})")
        self.strategy.load(state)
        self.scheduler.load_state_dict(state["scheduler"])
        sampler = getattr(self.rb, "sampler", None)
        if sampler is not None and state.get("sampler") is not None:
            sampler.load_state_dict(state["sampler"])
        for k, m in self.extra_state.items():
            if k in state.get("extra", {}):
                m.load_state_dict(state["extra"][k])
        set_rng_state(state["rng"])
        self.step = int(state["step"])
        self.skipped_steps = int(state.get("skipped_steps", 0))

    def save(self) -> Path | None:
        """Atomically write this step's checkpoint in ``out_dir/checkpoints`` (see the strategy for the layout).

        Call on every rank (a collective when sharded, as :meth:`train` does);
        returns the checkpoint's path (None on ranks that write nothing).

        Raises:
            NonFiniteError: the weights, EMA or optimiser state hold NaN/inf
                (nothing is written, older checkpoints are kept).
        """
        return self.strategy.save(self._common_state(), self.out_dir / "checkpoints", self.step,
                                  self.cfg.train.keep_last)

    # -- the run folder ----------------------------------------------------------------------------
    def start(self) -> None:
        """Take the run folder and prepare it once, before anything is written in it (``train()`` calls it).

        Locks it for this run (another live process holding it is refused by
        name, :class:`~nowwam.folder_lock.FolderBusyError`), checks it is
        writable, removes temp files of a killed checkpoint write, refuses a
        fresh run in a used folder (or moves the old run aside, by
        ``train.used_out_dir``) and, with ``train.resume``, resumes. If any of
        that fails the folder is released again (the run did not start).
        """
        if not self._locked:  # the run folder is this run's alone, until train() ends or close()
            # every rank takes part (a collective), so all ranks must agree on _locked, not only rank 0
            self._lock = on_main_rank(lambda: lock_run_dir(self.out_dir))
            self._locked = True
        if self._started:
            return
        tc = self.cfg.train
        try:
            on_main_rank(lambda: prepare_run_dir(self.out_dir, resume=tc.resume, used_out_dir=tc.used_out_dir,
                                                 locked=True))
            if tc.resume:
                self.maybe_resume()
            self.metrics.truncate_after(self.step)  # drop rows logged after the checkpoint we start from
        except BaseException:
            self.close()
            raise
        self._started = True

    def close(self) -> None:
        """Release the run folder (``train()`` does when it ends); a later ``start()`` or ``train()`` takes it again."""
        if self._lock is not None:
            self._lock.release()
        self._lock, self._locked = None, False

    def maybe_resume(self) -> bool:
        """Load the newest valid checkpoint in ``out_dir`` if there is one.

        A corrupt newest checkpoint (or one with a broken RNG, sampler or step
        block) is skipped with a warning naming it. The stored config is
        compared with this trainer's: a difference in a field that changes the
        model, objective or data raises :class:`ResumeConfigError` listing it;
        other differences (step budget, cadences, logging) are allowed and
        reported. A resume says so: ``resuming from step N (<checkpoint>)``
        (logged; on stderr when the program configured no logging).
        """
        sampler = getattr(self.rb, "sampler", None)
        found = self.strategy.find_checkpoint(self.out_dir / "checkpoints",
                                              lambda state: check_resume_state(state, sampler=sampler))
        if found is None:
            return False
        path, state = found
        fatal, harmless = resume_conflicts(state["config"], self.cfg.to_dict())
        stored_data = state.get("data_identity") or {}
        for key in sorted(set(stored_data) | set(self.data_identity)):
            old, new = stored_data.get(key), self.data_identity.get(key)
            if plain(old) != plain(new):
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
        self.strategy.note_saved(self.step)
        if self.rank == 0:  # a rerun that silently went on from an old run would surprise
            with shown(_log, stream=sys.stderr):
                _log.info("resuming from step %d (%s)", self.step, path)
        return True
