"""The frame ``k`` steps ahead (or behind) of every frame, inside its own episode.

The paper's future-target baseline (ImageWAM-style, ``visual_target="future"``,
``target_offset=16``) denoises the latent of frame ``t + 16`` instead of frame
``t``. A uniformly sampled frame must therefore carry the latent of another
frame of *its* episode. Rather than gathering neighbours at sample time, the
row index of that frame is computed once per dataset; indexing the latent
cache with it gives a ``[N, ...]`` target table that sits in the replay buffer
beside the current latents.

Near the episode end there is no frame ``t + k``: the index is clamped to the
episode's last frame (the scene at the end of the demonstration), as the
action chunks repeat the last action there (:mod:`nowwam.data.chunking`).
Likewise a past target ``t - k`` is clamped to the first frame.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch

__all__ = ["offset_frame_index"]


def offset_frame_index(episodes: Sequence[Mapping[str, int]], offset: int, num_frames: int | None = None) -> torch.Tensor:
    """Row of the frame ``offset`` steps away from each frame, clamped to its episode.

    Args:
        episodes: the dataset's episode table (``FrameDataset.episodes``): rows
            with ``"start"`` and ``"length"``, in any order, covering the frames
            without overlap.
        offset: frames ahead (``> 0``, future target) or behind (``< 0``, past
            target); ``0`` maps every frame to itself.
        num_frames: the dataset's length; if given, the episodes must cover
            exactly ``0 .. num_frames - 1``.

    Returns:
        ``int64 [num_frames]``: for row ``i`` of episode ``[s, s + T)``, the row
        ``clamp(i + offset, s, s + T - 1)``.

    Raises:
        ValueError: an episode row without ``start``/``length``, an empty or
            overlapping episode, or episodes that do not cover ``num_frames``.

    Examples:
        >>> eps = [{"start": 0, "length": 4}, {"start": 4, "length": 3}]
        >>> offset_frame_index(eps, 2).tolist()
        [2, 3, 3, 3, 6, 6, 6]
        >>> offset_frame_index(eps, -1).tolist()
        [0, 0, 1, 2, 4, 4, 5]
    """
    if isinstance(offset, bool) or not isinstance(offset, int):
        raise TypeError(f"offset_frame_index: offset must be an int, got {type(offset).__name__}.")
    rows = []
    for i, ep in enumerate(episodes):
        try:
            start, length = int(ep["start"]), int(ep["length"])
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"offset_frame_index: episode row {i} needs int 'start' and 'length', got {dict(ep)!r}.") from err
        if length <= 0 or start < 0:
            raise ValueError(f"offset_frame_index: episode row {i} has start={start}, length={length}; "
                             "expected start >= 0 and length >= 1.")
        rows.append((start, length, i))
    rows.sort()
    total = sum(length for _, length, _ in rows)
    n = total if num_frames is None else int(num_frames)
    index = torch.full((n,), -1, dtype=torch.long)
    cursor = 0
    for start, length, i in rows:
        if start != cursor:
            what = "overlaps the previous one" if start < cursor else f"leaves rows {cursor}..{start - 1} uncovered"
            raise ValueError(f"offset_frame_index: episode row {i} (start={start}) {what}.")
        if start + length > n:
            raise ValueError(f"offset_frame_index: episode row {i} ends at row {start + length - 1}, past the "
                             f"dataset's {n} frames.")
        rows_of_ep = torch.arange(start, start + length)
        index[start : start + length] = (rows_of_ep + offset).clamp(start, start + length - 1)
        cursor = start + length
    if cursor != n:
        raise ValueError(f"offset_frame_index: the episodes cover {cursor} frames, the dataset has {n}.")
    return index
