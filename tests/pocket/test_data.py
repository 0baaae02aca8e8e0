"""Rendering pretraining frames in the simulator, and one whole (tiny-budget) pocket build."""
import importlib.util
import json

import pytest
import torch

from nowwam.pocket.data import PocketFrames, RenderConfig, load_frames, render_frames

HAS_LIBERO = importlib.util.find_spec("libero") is not None


def test_render_config_is_checked_and_fingerprinted():
    assert RenderConfig().fingerprint() != RenderConfig(frames_per_episode=2).fingerprint()
    with pytest.raises(ValueError, match="image_size"):
        RenderConfig(image_size=40)
    with pytest.raises(ValueError, match="episodes_per_task"):
        RenderConfig(episodes_per_task=0)


def test_held_out_split_keeps_episodes_whole():
    f = PocketFrames(torch.zeros(30, 3, 16, 32, dtype=torch.uint8), torch.zeros(30, dtype=torch.long),
                     torch.arange(30) // 3, ["x"])
    train, held = f.split(0.3, seed=1)
    assert len(train) + len(held) == 30 and len(held) == 9
    assert not set(f.episode[held].tolist()) & set(f.episode[train].tolist())


@pytest.mark.slow
@pytest.mark.skipif(not HAS_LIBERO, reason="needs the [libero] extra (CI installs it)")
def test_render_two_tasks_then_build_a_tiny_stack(tmp_path):
    from nowwam.pocket.build import PocketConfig, build_pocket, read_pocket_meta
    from nowwam.pocket.captions import libero_instructions
    from nowwam.pocket.t2i import T2IConfig
    from nowwam.pocket.vae import VAEConfig

    render = RenderConfig(suites=("libero_object",), task_ids=(0, 1), episodes_per_task=1, frames_per_episode=3,
                          steps_between_frames=4, scripted_fraction=1.0)
    folder = render_frames(render, tmp_path / "cache" / "pocket", workers=2, progress=False)
    frames = load_frames(folder)
    assert frames.images.shape == (6, 3, 64, 128) and frames.images.dtype == torch.uint8
    assert frames.instructions == libero_instructions(["libero_object"])["libero_object"][:2]
    assert frames.task_index.tolist() == [0, 0, 0, 1, 1, 1]
    assert frames.images.float().std() > 10  # real scenes, not blank frames
    assert not torch.equal(frames.images[0], frames.images[2])  # the arm moved between kept frames
    meta = json.loads((folder / "dataset.json").read_text())
    assert meta["frames"] == 6 and meta["fingerprint"] == render.fingerprint()
    # cached: a second call renders nothing
    stamp = (folder.parent / meta["tasks_dir"] / "libero_object_000.npz").stat().st_mtime_ns
    assert render_frames(render, tmp_path / "cache" / "pocket", workers=2, progress=False) == folder
    assert (folder.parent / meta["tasks_dir"] / "libero_object_000.npz").stat().st_mtime_ns == stamp

    # the whole build on those frames, with step budgets
    cfg = PocketConfig(render=render, vae=VAEConfig(minutes=0, max_steps=3, batch_size=4),
                       t2i=T2IConfig(minutes=0, max_steps=3, batch_size=4, eval_every=1, sample_steps=2), held_out=0.5)
    logs = []  # the frames above are reused: build_pocket renders into <cache>/pocket too
    stack = build_pocket(cfg, tmp_path / "cache", out=tmp_path / "stack", progress=False, log=logs.append)
    meta = read_pocket_meta(stack)
    assert meta["frames"] == 6 and meta["vae"]["steps"] == 3 and meta["dit"]["steps"] == 3
    assert (stack / "samples.png").exists() and (stack / "reconstructions.png").exists()
    assert not any("warning" in line for line in logs)  # both stages ran their full step budgets
    logs.clear()
    build_pocket(cfg, tmp_path / "cache", out=tmp_path / "stack", progress=False, log=logs.append)
    assert any("up to date" in line for line in logs)

    # a wall-clock cap that ends the DiT before its step budget: the build says the stack is weaker
    short = PocketConfig(render=render, vae=cfg.vae, t2i=T2IConfig(minutes=1e-7, max_steps=1000, batch_size=4,
                                                                   eval_every=1, sample_steps=2), held_out=0.5)
    logs.clear()
    build_pocket(short, tmp_path / "cache", out=tmp_path / "short", progress=False, log=logs.append)
    assert any("reusing the VAE" in line for line in logs)
    warning = next(line for line in logs if "warning" in line)
    assert "DiT stopped at its" in warning and "of 1000 steps" in warning and "--dit-minutes" in warning
