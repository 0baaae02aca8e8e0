"""MP4 encode/decode of ``uint8`` frame stacks with PyAV (FFmpeg bundled in the wheel).

LeRobot v2.x keeps each camera of each episode in its own MP4. These two
helpers are the only place nowwam touches video, so the codec choice stays in
one spot:

* ``"libx264rgb"`` with ``qp=0``: *lossless* RGB H.264 (decodes bit-exactly);
  larger files, used by the tests and for small scripted datasets.
* ``"libx264"`` (yuv420p, CRF 18) and ``"libsvtav1"`` (yuv420p, CRF 30, LeRobot's
  own default): lossy; need even width and height.
"""
from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import numpy as np

__all__ = ["VIDEO_CODECS", "encode_video", "decode_video"]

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
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), mode="w") as container:
        stream = container.add_stream(codec, rate=Fraction(fps).limit_denominator(1000))
        stream.width, stream.height, stream.pix_fmt = w, h, pix_fmt
        stream.options = {**default_opts, **(options or {})}
        for img in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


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
