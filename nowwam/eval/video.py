"""Episode and attention videos: H.264 MP4 through PyAV, an animated GIF only when PyAV cannot encode.

One writer for every video nowwam makes: :func:`nowwam.data.video.encode_video`
(PyAV, a declared dependency whose wheel bundles FFmpeg with ``libx264``). The
frames are H.264 in yuv420p, which browsers play inline (the HTML run report
embeds them); odd sides are padded by one black row / column, as yuv420p needs
even ones. If PyAV is missing or fails, the GIF fallback (Pillow) says why in
the log. Both are written atomically and never through a planted symlink.
"""
from __future__ import annotations

import io
import logging
import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from nowwam.safe_write import UnsafePathError, atomic_write

__all__ = ["VIDEO_CODEC", "save_video"]

log = logging.getLogger(__name__)

#: the codec of episode and attention videos (see :data:`nowwam.data.video.VIDEO_CODECS`)
VIDEO_CODEC = "libx264"


def save_video(frames: torch.Tensor, path: str | os.PathLike, fps: int = 10) -> Path:
    """Write ``uint8 [T, 3, H, W]`` frames as an H.264 ``.mp4``; returns the file written.

    Falls back to ``<path>.gif`` (Pillow) only when PyAV cannot encode, logging the reason.

    Raises:
        ValueError: frames of another dtype or shape.
        UnsafePathError: ``path`` is a symlink pointing out of its folder (never a GIF instead).

    Examples:
        >>> import tempfile
        >>> p = save_video(torch.zeros(2, 3, 7, 8, dtype=torch.uint8), tempfile.mkdtemp() + "/v.mp4")
        >>> p.suffix, p.read_bytes()[4:8]
        ('.mp4', b'ftyp')
    """
    if frames.ndim != 4 or frames.shape[1] != 3 or frames.dtype != torch.uint8 or frames.shape[0] == 0:
        raise ValueError(f"frames must be uint8 [T > 0, 3, H, W], got {frames.dtype} {tuple(frames.shape)} for {path}")
    path = Path(path).with_suffix(".mp4")
    # yuv420p needs even sides: pad the last row / column instead of failing
    frames = F.pad(frames, (0, frames.shape[-1] % 2, 0, frames.shape[-2] % 2))
    array = frames.permute(0, 2, 3, 1).contiguous().numpy()
    try:
        from nowwam.data.video import encode_video

        encode_video(array, path, fps=fps, codec=VIDEO_CODEC)
        return path
    except UnsafePathError:
        raise
    except Exception as err:  # noqa: BLE001 - no PyAV, or an FFmpeg build without the codec
        log.warning("PyAV could not write %s (%s: %s); writing an animated GIF instead", path, type(err).__name__, err)
    from PIL import Image

    gif = path.with_suffix(".gif")
    images = [Image.fromarray(np.ascontiguousarray(a)) for a in array]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return atomic_write(gif, buffer.getvalue())
