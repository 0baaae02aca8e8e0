"""A long conversion's bookkeeping: disk space checked up front, progress with frames/s and ETA, per-episode resume.

At the users' scale (the authors' four LIBERO suites: ~300 k frames) a
conversion runs for hours, so :func:`~nowwam.data.frame_writer.build_frame_dataset`

* checks, once the first episode says how many bytes a frame takes, that the
  folder's file system has room for all of them (:func:`check_disk_space`),
  and refuses naming the folder, the bytes needed and the bytes free, before
  writing anything (the memory-mapped files are sparse: without the check the
  conversion would fail hours in);
* reports frames/s and the time left (:class:`ConversionProgress`: a tqdm bar
  in frames when ``progress=True``, and a log line every 30 s whatever the
  terminal);
* writes into ``out_dir/.frames.<fingerprint>.partial/`` with a journal
  (:class:`ResumeJournal`, JSON, ``.frames.<fingerprint>.partial.json``
  beside it) of the episodes already in, so a conversion
  killed half-way resumes at the first episode not written, and only a
  conversion of the same sources and options (same fingerprint) reuses it.
"""
from __future__ import annotations

import errno
import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

import torch

from nowwam.progress_bar import progress_bar
from nowwam.safe_write import atomic_write

__all__ = ["check_disk_space", "ConversionProgress", "ResumeJournal", "partial_dir", "frame_bytes"]

log = logging.getLogger(__name__)

#: at most this many seconds of converted episodes are lost when a conversion is killed
_JOURNAL_EVERY_S = 5.0
#: a log line with frames/s and ETA at most this often
_LOG_EVERY_S = 30.0


def partial_dir(out_dir: Path, data_dir: str, fingerprint: str) -> Path:
    """Where a conversion of ``fingerprint`` writes its frames until it is complete.

    Examples:
        >>> partial_dir(Path("/data/out"), "frames", "ab12").name
        '.frames.ab12.partial'
    """
    if not fingerprint or not all(c.isalnum() or c in "-_" for c in fingerprint):
        raise ValueError(f"conversion fingerprint {fingerprint!r} is not a plain name.")
    return out_dir / f".{data_dir}.{fingerprint}.partial"


def frame_bytes(frame: Any) -> int:
    """Bytes one frame of a ``[T]`` TensorDict takes in memory-mapped storage.

    Examples:
        >>> from tensordict import TensorDict
        >>> frame_bytes(TensorDict({"a": torch.zeros(5, 3, 4, 4, dtype=torch.uint8), "b": torch.zeros(5, 2)}, [5]))
        56
    """
    return int(sum(v[0].numel() * v.element_size() for v in frame.values(True, True)))


def _human(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TiB"


def check_disk_space(folder: Path, needed: int, where: str) -> None:
    """Raise ``OSError(ENOSPC)`` naming ``folder`` when its file system has less than ``needed`` bytes free.

    Examples:
        >>> import tempfile
        >>> check_disk_space(Path(tempfile.gettempdir()), 1, "demo")   # one byte fits
        >>> check_disk_space(Path(tempfile.gettempdir()), 1 << 62, "demo")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        OSError: [Errno 28] demo: converting needs 4194304.0 TiB in ... but only ... are free there...
    """
    free = shutil.disk_usage(folder).free
    if needed > free:
        raise OSError(errno.ENOSPC, f"{where}: converting needs {_human(needed)} in {folder} but only {_human(free)} "
                                    f"are free there ({needed} > {free} bytes); free space, choose another out_dir, or "
                                    "store smaller frames (image_size=..., e.g. the training size).")


class ConversionProgress:
    """Frames/s and the time left of a conversion: a progress bar (optional) and a log line every 30 s.

    Args:
        total: frames to convert.
        done: frames already converted (a resumed conversion).
        desc: what is converted (shown and logged).
        bar: show a progress bar (:func:`nowwam.progress_bar.progress_bar`).
    """

    def __init__(self, total: int, done: int = 0, desc: str = "converting", bar: bool = False) -> None:
        self.total, self.done, self.desc = int(total), int(done), desc
        self.start_done, self.t0 = self.done, time.monotonic()
        self.last_log = self.t0
        self.bar = None
        if bar:  # a tqdm bar on a terminal; plain lines every 30 s or 10 % in a log file
            self.bar = progress_bar(total=self.total, initial=self.done, desc=desc, unit="frame", unit_scale=True)

    def rate(self) -> float:
        """Frames per second since this conversion (or resume) started."""
        return (self.done - self.start_done) / max(time.monotonic() - self.t0, 1e-9)

    def line(self) -> str:
        """``"1200/300000 frames, 850.0 frames/s, ETA 5:50:40"``."""
        rate = self.rate()
        left = (self.total - self.done) / rate if rate > 0 else float("inf")
        eta = "?" if left == float("inf") else time.strftime("%H:%M:%S", time.gmtime(left)) if left < 86400 else f"{left / 3600:.0f} h"
        return f"{self.done}/{self.total} frames, {rate:.1f} frames/s, ETA {eta}"

    def update(self, frames: int) -> None:
        self.done += int(frames)
        if self.bar is not None:
            self.bar.update(int(frames))
        now = time.monotonic()
        if now - self.last_log >= _LOG_EVERY_S and self.done < self.total:
            self.last_log = now
            log.info("%s: %s", self.desc, self.line())

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        log.info("%s: %s", self.desc, self.line())


class ResumeJournal:
    """The episodes a partial conversion holds, in a JSON journal beside its folder (written atomically).

    Attributes:
        episodes: the sidecar rows of the episodes written.
        cursor: frames written.
        stats: the running statistics (per key: lists of floats).
        files: ``{relative path: size}`` of the pre-allocated memmap files.
    """

    def __init__(self, folder: Path, path: Path, fingerprint: str, total_frames: int) -> None:
        self.folder, self.path, self.fingerprint, self.total_frames = folder, path, fingerprint, int(total_frames)
        self.episodes: list[dict] = []
        self.cursor = 0
        self.stats: dict[str, dict | None] = {}
        self.files: dict[str, int] = {}
        self.last_write = 0.0

    @classmethod
    def load(cls, folder: Path, path: Path, fingerprint: str, total_frames: int) -> "ResumeJournal | None":
        """The journal ``path`` of a partial conversion of ``fingerprint`` in ``folder``, or None (nothing usable)."""
        if folder.is_symlink() or not folder.is_dir() or path.is_symlink() or not path.is_file():
            return None
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return None
        if (not isinstance(doc, dict) or doc.get("fingerprint") != fingerprint
                or doc.get("total_frames") != int(total_frames) or not isinstance(doc.get("episodes"), list)):
            return None
        out = cls(folder, path, fingerprint, total_frames)
        try:
            out.episodes = [dict(r) for r in doc["episodes"]]
            out.cursor = int(doc["cursor"])
            out.files = {str(k): int(v) for k, v in doc["files"].items()}
            out.stats = {k: None if v is None else {n: torch.tensor(x, dtype=torch.float64) for n, x in v.items()}
                         for k, v in doc["stats"].items()}
        except (KeyError, TypeError, ValueError):
            return None
        if out.cursor != sum(int(r["length"]) for r in out.episodes) or not 0 < out.cursor <= out.total_frames:
            return None
        return out

    def write(self, force: bool = False) -> None:
        """Record the episodes written so far (at most every 5 s unless ``force``)."""
        now = time.monotonic()
        if not force and now - self.last_write < _JOURNAL_EVERY_S:
            return
        self.last_write = now
        stats = {k: None if v is None else {n: t.tolist() for n, t in v.items()} for k, v in self.stats.items()}
        doc = {"fingerprint": self.fingerprint, "total_frames": self.total_frames, "cursor": self.cursor,
               "episodes": self.episodes, "stats": stats, "files": self.files}
        atomic_write(self.path, json.dumps(doc), root=self.path.parent)

    def remove(self) -> None:
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
