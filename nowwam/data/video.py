"""MP4 encode/decode of ``uint8`` frame stacks with PyAV (FFmpeg bundled in the wheel).

LeRobot v2.x keeps each camera of each episode in its own MP4; v3.0 puts
several episodes back to back in one MP4 and says at which timestamp each
starts (:func:`decode_video_at` decodes only the frames asked for). These
helpers are the only place nowwam touches video, so the codec choice stays in
one spot:

* ``"libx264rgb"`` with ``qp=0``: *lossless* RGB H.264 (decodes bit-exactly);
  larger files, used by the tests and for small scripted datasets.
* ``"libx264"`` (yuv420p, CRF 18) and ``"libsvtav1"`` (yuv420p, CRF 30, LeRobot's
  own default): lossy; need even width and height. ``libx264`` is what every
  browser plays, so episode and attention videos use it
  (:func:`nowwam.eval.video.save_video`).

A file is encoded in memory (no larger than the frames it is given) and then
written with :func:`nowwam.safe_write.atomic_write`: a crash never leaves half
an MP4, and a symlink planted at the target's name is never written through.
"""
from __future__ import annotations

import io
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

from nowwam.safe_write import atomic_write

__all__ = ["VIDEO_CODECS", "encode_video", "decode_video", "decode_video_at"]

#: codec name -> (pixel format, default encoder options, lossless)
VIDEO_CODECS: dict[str, tuple[str, dict[str, str], bool]] = {
    "libx264rgb": ("rgb24", {"qp": "0", "preset": "veryfast"}, True),
    "libx264": ("yuv420p", {"crf": "18", "preset": "veryfast", "g": "2"}, False),
    "libsvtav1": ("yuv420p", {"crf": "30", "preset": "10", "g": "2"}, False),
}


def _av():
    try:
        import av
    except ImportError as err:  # pragma: no cover - exercised only without the dep
        raise ImportError("nowwam.data video support needs PyAV: `pip install av`.") from err
    return av


def encode_video(frames: np.ndarray, path: str | os.PathLike, fps: float, codec: str = "libx264rgb", options: dict[str, str] | None = None) -> None:
    """Write ``frames`` ``uint8 [T, H, W, 3]`` to an MP4 file.

    The file is encoded in memory and written with
    :func:`~nowwam.safe_write.atomic_write`: a crash never leaves half a video,
    and a symlink planted at ``path`` is replaced, never written through (one
    pointing out of its folder is refused).

    Examples:
        >>> import tempfile, os
        >>> frames = np.random.default_rng(0).integers(0, 256, (3, 8, 8, 3), dtype=np.uint8)
        >>> path = os.path.join(tempfile.mkdtemp(), "v.mp4")
        >>> encode_video(frames, path, fps=10)
        >>> bool((decode_video(path) == frames).all())         # lossless codec
        True
    """
    if codec not in VIDEO_CODECS:
        raise ValueError(f"encode_video: unknown codec {codec!r}; expected one of {sorted(VIDEO_CODECS)}.")
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"encode_video: frames must be uint8 [T, H, W, 3], got {frames.dtype} {frames.shape} for {path}.")
    pix_fmt, default_opts, _ = VIDEO_CODECS[codec]
    t, h, w, _ = frames.shape
    if pix_fmt == "yuv420p" and (h % 2 or w % 2):
        raise ValueError(f"encode_video: codec {codec!r} (yuv420p) needs even height and width, got {h}x{w} for {path}.")
    av = _av()
    buffer = io.BytesIO()
    with av.open(buffer, mode="w", format="mp4") as container:
        stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = w, h, pix_fmt
        stream.options = {**default_opts, **(options or {})}
        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    atomic_write(path, buffer.getvalue())


def decode_video(path: str | os.PathLike) -> np.ndarray:
    """Decode every frame of an MP4 file to ``uint8 [T, H, W, 3]``.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file cannot be decoded (names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"decode_video: video file {path} not found.")
    av = _av()
    try:
        with av.open(str(path)) as container:
            frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    except Exception as err:  # PyAV raises several error types (InvalidDataError, ...)
        raise ValueError(f"decode_video: cannot decode video file {path}: {type(err).__name__}: {err}") from err
    if not frames:
        raise ValueError(f"decode_video: video file {path} holds no frames.")
    return np.stack(frames)


def decode_video_at(path: str | os.PathLike, timestamps, fps: float, where: str = "") -> np.ndarray:
    """Decode the frames shown at ``timestamps`` (seconds) to ``uint8 [len(timestamps), H, W, 3]``.

    Seeks to the keyframe before the first timestamp and decodes only up to
    the last one, so reading one episode of a multi-episode LeRobot v3.0 MP4
    does not decode the whole file. Each timestamp takes the frame whose
    presentation time is nearest, within half a frame (``0.5 / fps``).

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file cannot be decoded, or holds no frame at one of
            the timestamps (names the file, the timestamp and ``where``).

    Examples:
        >>> import tempfile, os
        >>> frames = np.random.default_rng(0).integers(0, 256, (6, 8, 8, 3), dtype=np.uint8)
        >>> path = os.path.join(tempfile.mkdtemp(), "v.mp4")
        >>> encode_video(frames, path, fps=10)
        >>> bool((decode_video_at(path, [0.3, 0.4], fps=10) == frames[3:5]).all())
        True
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"decode_video: video file {path} not found{f' (needed by {where})' if where else ''}.")
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if ts.size == 0:
        raise ValueError(f"decode_video_at: no timestamps asked of {path}{f' ({where})' if where else ''}.")
    tol = 0.5 / float(fps)
    start, stop = float(ts.min()) - tol, float(ts.max()) + tol
    av = _av()
    frames, times = [], []
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if start > 0 and stream.time_base is not None:
                container.seek(int(start / stream.time_base), stream=stream, backward=True, any_frame=False)
            for frame in container.decode(stream):
                t = frame.time
                if t is None or t < start:
                    continue
                if t > stop:
                    break
                frames.append(frame.to_ndarray(format="rgb24"))
                times.append(t)
    except Exception as err:  # PyAV raises several error types (InvalidDataError, ...)
        raise ValueError(f"decode_video: cannot decode video file {path}: {type(err).__name__}: {err}") from err
    suffix = f" (needed by {where})" if where else ""
    if not frames:
        raise ValueError(f"video file {path} has no frames between {max(start, 0):.3f} s and {stop:.3f} s{suffix}.")
    times_arr = np.asarray(times)
    nearest = np.abs(times_arr[None, :] - ts[:, None]).argmin(1)
    off = np.abs(times_arr[nearest] - ts)
    if (off > tol + 1e-9).any():
        bad = float(ts[int(off.argmax())])
        raise ValueError(f"video file {path} has no frame at {bad:.3f} s{suffix}: it has {len(times)} frames from "
                         f"{times_arr.min():.3f} s to {times_arr.max():.3f} s there (fps {fps:g}).")
    return np.stack(frames)[nearest]
