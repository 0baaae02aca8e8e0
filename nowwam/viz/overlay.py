"""Token-grid maps onto camera pixels: upsampling, heat-map overlays, strips and videos."""
from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Sequence

import torch
import torch.nn.functional as F

from nowwam.safe_write import atomic_write

__all__ = ["attention_video_frames", "overlay_map", "save_attention_strip", "save_attention_video", "to_uint8_frame",
           "upsample_map"]


def upsample_map(attention: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``[h, w]`` token map -> ``[H, W]`` pixels (each token covers an ``H/h x W/w`` patch, bilinear in between).

    Examples:
        >>> upsample_map(torch.eye(2), (4, 4)).shape
        torch.Size([4, 4])
    """
    if attention.ndim != 2:
        raise ValueError(f"upsample_map: expected a [h, w] map, got shape {tuple(attention.shape)}.")
    h, w = attention.shape
    if size[0] % h or size[1] % w or size[0] // h != size[1] // w:
        raise ValueError(f"upsample_map: a {h}x{w} token grid does not tile a {size[0]}x{size[1]} frame evenly.")
    out = F.interpolate(attention.float()[None, None], size=size, mode="bilinear", align_corners=False)
    return out[0, 0]


def to_uint8_frame(pixels: torch.Tensor) -> torch.Tensor:
    """``[3, H, W]`` frame as ``uint8``: floats in ``[-1, 1]`` (the encoders' input) or ``uint8`` as is."""
    if pixels.ndim != 3 or pixels.shape[0] != 3:
        raise ValueError(f"to_uint8_frame: expected [3, H, W], got {tuple(pixels.shape)}.")
    if pixels.dtype == torch.uint8:
        return pixels
    return ((pixels.float().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8)


def overlay_map(frame: torch.Tensor, attention: torch.Tensor, alpha: float = 0.55, cmap: str = "inferno") -> torch.Tensor:
    """Blend a colour-mapped ``[h, w]`` map over a ``uint8 [3, H, W]`` frame (the map is scaled by its max).

    Examples:
        >>> out = overlay_map(torch.zeros(3, 8, 16, dtype=torch.uint8), torch.rand(2, 4))
        >>> out.shape, out.dtype
        (torch.Size([3, 8, 16]), torch.uint8)
    """
    from matplotlib import colormaps

    frame = to_uint8_frame(frame)
    heat = upsample_map(attention, tuple(frame.shape[-2:]))
    heat = heat / heat.max().clamp_min(1e-12)
    rgb = torch.from_numpy(colormaps[cmap](heat.numpy())[..., :3]).permute(2, 0, 1).float() * 255
    mixed = (1 - alpha) * frame.float() + alpha * rgb
    return mixed.round().clamp(0, 255).to(torch.uint8)


def _pick(n: int, most: int) -> list[int]:
    """At most ``most`` evenly spaced indices of ``range(n)``, first and last included.

    Examples:
        >>> _pick(2, 8), _pick(10, 4)
        ([0, 1], [0, 3, 6, 9])
    """
    k = min(n, most)
    return sorted({round(i * (n - 1) / max(k - 1, 1)) for i in range(k)})


def save_attention_strip(
    frames: torch.Tensor,
    rows: dict[str, torch.Tensor],
    path: str | os.PathLike,
    *,
    title: str = "",
    steps: Sequence[int] | None = None,
    most: int = 8,
) -> Path:
    """A PNG grid: the RGB frames on top, one row of overlays per entry of ``rows`` (``[N, h, w]`` maps).

    ``steps`` labels the columns (env step of each replanning); at most
    ``most`` evenly spaced replanning steps are shown.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = frames.shape[0]
    if n == 0:
        raise ValueError("save_attention_strip: no frames to draw.")
    for name, maps in rows.items():
        if maps.shape[0] != n:
            raise ValueError(f"save_attention_strip: row {name!r} has {maps.shape[0]} maps for {n} frames.")
    cols = _pick(n, most)
    aspect = frames.shape[-1] / frames.shape[-2]
    fig, axes = plt.subplots(1 + len(rows), len(cols), figsize=(1.6 * aspect * len(cols), 1.7 * (1 + len(rows))),
                             squeeze=False)
    for j, i in enumerate(cols):
        images = [to_uint8_frame(frames[i])] + [overlay_map(frames[i], maps[i]) for maps in rows.values()]
        for r, image in enumerate(images):
            ax = axes[r, j]
            ax.imshow(image.permute(1, 2, 0).numpy())
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"step {steps[i]}" if steps is not None else f"call {i}", fontsize=8)
            if j == 0:
                ax.set_ylabel(["observation", *rows][r], fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    buffer = io.BytesIO()  # rendered in memory, written atomically, never through a planted link
    try:
        fig.savefig(buffer, format="png", dpi=110)
    finally:
        plt.close(fig)
    return atomic_write(path, buffer.getvalue())


def attention_video_frames(frames: torch.Tensor, rows: dict[str, torch.Tensor]) -> torch.Tensor:
    """``uint8 [N, 3, H * len(rows), W]``: the overlays of each row stacked vertically, one frame per replanning step."""
    out = []
    for i in range(frames.shape[0]):
        out.append(torch.cat([overlay_map(frames[i], maps[i]) for maps in rows.values()], dim=-2))
    return torch.stack(out)


def save_attention_video(frames: torch.Tensor, rows: dict[str, torch.Tensor], path: str | os.PathLike,
                         fps: int = 2) -> Path:
    """Write :func:`attention_video_frames` as an H.264 MP4 with the one video writer (:func:`nowwam.eval.video.save_video`)."""
    from nowwam.eval.video import save_video

    return save_video(attention_video_frames(frames, rows), path, fps=fps)

