"""Episode videos: mp4 when an ffmpeg writer is installed, else an animated gif."""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import torch

__all__ = ["save_video"]


def save_video(frames: torch.Tensor, path: str | os.PathLike, fps: int = 10) -> Path:
    """Write ``uint8 [T, 3, H, W]`` frames; returns the file written.

    Uses ``imageio`` + ``imageio-ffmpeg`` for ``.mp4`` if importable, otherwise
    falls back to a ``.gif`` through Pillow (always available with LIBERO).

    Examples:
        >>> import tempfile
        >>> p = save_video(torch.zeros(2, 3, 8, 8, dtype=torch.uint8), tempfile.mkdtemp() + "/v.mp4")
        >>> p.suffix in (".mp4", ".gif") and p.exists()
        True
    """
    if frames.ndim != 4 or frames.shape[1] != 3 or frames.dtype != torch.uint8:
        raise ValueError(f"frames must be uint8 [T, 3, H, W], got {frames.dtype} {tuple(frames.shape)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    array = frames.permute(0, 2, 3, 1).contiguous().numpy()
    if path.suffix == ".mp4" and importlib.util.find_spec("imageio_ffmpeg") is not None:
        import imageio

        imageio.mimsave(path, list(array), fps=fps)
        return path
    from PIL import Image

    path = path.with_suffix(".gif")
    images = [Image.fromarray(np.ascontiguousarray(a)) for a in array]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path
