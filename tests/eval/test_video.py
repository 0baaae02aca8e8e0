"""Issue 22 item 3: one video writer (PyAV, H.264 MP4) for episode and attention videos; GIF only when PyAV fails,
with the reason logged; library code logs instead of printing."""
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from nowwam.data.video import decode_video
from nowwam.eval import ConstantChunkPolicy, EvalTask, evaluate
from nowwam.eval.video import save_video

HERE = Path(__file__).parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(HERE))
from fake_env import fake_env_fn  # noqa: E402


def _codec(path):
    import av

    with av.open(str(path)) as container:
        return container.streams.video[0].codec_context.name


def test_save_video_writes_h264_mp4_with_pyav(tmp_path):
    ramp = torch.linspace(0, 255, 22).round().to(torch.uint8)
    frames = ramp.expand(5, 3, 15, 22).clone()  # odd height: padded for yuv420p
    frames[:, 0] = torch.arange(5, dtype=torch.uint8)[:, None, None] * 40
    path = save_video(frames, tmp_path / "v.mp4", fps=10)
    assert path == tmp_path / "v.mp4" and _codec(path) == "h264"
    decoded = decode_video(path)
    assert decoded.shape == (5, 16, 22, 3)
    # lossy but close (CRF 18): the picture is the one given
    error = np.abs(decoded[:, :15].astype(int) - frames.permute(0, 2, 3, 1).numpy().astype(int)).mean()
    assert error < 8


def test_gif_only_when_pyav_fails_and_the_reason_is_logged(tmp_path, monkeypatch, caplog):
    import nowwam.data.video

    def broken(*args, **kwargs):
        raise RuntimeError("simulated FFmpeg build without libx264")

    monkeypatch.setattr(nowwam.data.video, "encode_video", broken)
    with caplog.at_level(logging.WARNING, logger="nowwam.eval.video"):
        path = save_video(torch.zeros(2, 3, 8, 8, dtype=torch.uint8), tmp_path / "v.mp4")
    assert path.suffix == ".gif" and path.read_bytes()[:6] == b"GIF89a"
    assert "simulated FFmpeg build without libx264" in caplog.text


def test_episode_and_attention_videos_are_mp4(tmp_path):
    from nowwam.viz.overlay import save_attention_video

    task = EvalTask("libero_goal", 0, name="t0", seed=0, options={"succeed_at": 3, "image_size": 8})
    record = evaluate([task], tmp_path / "r.jsonl", policy=ConstantChunkPolicy(), env_fn=fake_env_fn,
                      video_dir=tmp_path / "videos", progress=False)[0]
    assert record["video"].endswith(".mp4") and _codec(record["video"]) == "h264"
    video = save_attention_video(torch.zeros(2, 3, 8, 16, dtype=torch.uint8), {"a": torch.rand(2, 2, 4)},
                                 tmp_path / "att.mp4")
    assert video.suffix == ".mp4" and _codec(video) == "h264"


def test_verbose_episode_lines_go_through_logging(tmp_path, caplog):
    task = EvalTask("libero_goal", 0, name="t0", seed=0, options={"succeed_at": 2})
    with caplog.at_level(logging.INFO, logger="nowwam.eval.runner"):
        evaluate([task], tmp_path / "r.jsonl", policy=ConstantChunkPolicy(), env_fn=fake_env_fn, progress=False,
                 verbose=True)
    assert any(r.name == "nowwam.eval.runner" and "ok libero/libero_goal/t0" in r.getMessage() for r in caplog.records)
    # a caller that configured no logging still sees them (the tutorials' verbose=True)
    script = (f"import sys; sys.path.insert(0, {str(HERE)!r})\nfrom fake_env import fake_env_fn\n"
              "from nowwam.eval import ConstantChunkPolicy, EvalTask, evaluate\n"
              "evaluate([EvalTask('libero_goal', 0, name='t0', options={'succeed_at': 2})], sys.argv[1], "
              "policy=ConstantChunkPolicy(), env_fn=fake_env_fn, progress=False, verbose=True)")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path / "s.jsonl")], capture_output=True, text=True,
                         env=env, timeout=300)
    assert out.returncode == 0 and "ok libero/libero_goal/t0/-/0/0/" in out.stdout and " steps=2 " in out.stdout, out.stderr[-2000:]


@pytest.mark.parametrize("package", ["eval", "viz"])
def test_library_code_does_not_print(package):
    offenders = []
    for file in sorted((ROOT / "nowwam" / package).glob("*.py")):
        if file.name == "__main__.py":  # a command line may print
            continue
        for number, line in enumerate(file.read_text().splitlines(), 1):
            if re.search(r"(?<![\w.])print\(|\.write\(f?\"\[", line) and ">>>" not in line:
                offenders.append(f"{file.name}:{number}: {line.strip()}")
    assert not offenders, "\n".join(offenders)
