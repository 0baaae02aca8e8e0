"""Latent / text caches: reuse, rebuild on a new key, resume, verification."""
from __future__ import annotations

import json

import pytest
import torch

from data_helpers import write_lerobot
from nowwam.data import CacheMismatchError, LatentCache, build_cache, load_lerobot
from nowwam.data.cache import CacheKey, GatherFromTable, frame_pixels
from nowwam.keys import IMAGE_KEY, LATENT_KEY, TEXT_EMBEDS_KEY, TEXT_MASK_KEY


class CountingEncoder:
    """images [b, 3, H, 2H] -> latents [b, 4, H/4, H/2]; fails after `fail_after` calls if set."""

    def __init__(self, fail_after: int | None = None):
        self.calls = 0
        self.items = 0
        self.fail_after = fail_after

    def __call__(self, x):
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise KeyboardInterrupt("simulated interruption")
        self.calls += 1
        self.items += x.shape[0]
        pooled = torch.nn.functional.avg_pool2d(x, 4)
        return torch.cat([pooled, pooled.mean(1, keepdim=True)], 1)


@pytest.fixture
def dataset(tmp_path, episodes):
    return load_lerobot(write_lerobot(tmp_path / "src", episodes), tmp_path / "frames", progress=False)


def _build(root, ds, enc, cache_id="toy-vae@1", **kw):
    return build_cache(root, frame_pixels(ds, size=8), enc, cache_id=cache_id, dataset_fingerprint=ds.fingerprint,
                       resolution=(8, 16), num_items=len(ds), batch_size=10, progress=False, **kw)


def test_reused_on_second_run_and_rebuilt_for_new_encoder(tmp_path, dataset):
    enc = CountingEncoder()
    cache = _build(tmp_path / "cache", dataset, enc)
    assert enc.calls == 5 and cache.data[LATENT_KEY].shape == (43, 4, 2, 4)
    first = cache.data[LATENT_KEY].clone()
    again = CountingEncoder()
    cache2 = _build(tmp_path / "cache", dataset, again)
    assert again.calls == 0 and torch.equal(cache2.data[LATENT_KEY], first)
    other = CountingEncoder()
    cache3 = _build(tmp_path / "cache", dataset, other, cache_id="toy-vae@2")
    assert other.calls == 5 and cache3.path != cache.path
    # the latents match the encoder applied to the concatenated cameras
    ref = CountingEncoder()(frame_pixels(dataset, size=8)(0, 43))
    assert torch.allclose(first, ref)


def test_resume_after_interruption(tmp_path, dataset):
    with pytest.raises(KeyboardInterrupt):
        _build(tmp_path / "cache", dataset, CountingEncoder(fail_after=2))
    (path,) = [p for p in (tmp_path / "cache").iterdir() if not p.name.startswith(".")]  # not the builder lock
    assert json.loads((path / "progress.json").read_text()) == {"done": 20}
    with pytest.raises(CacheMismatchError, match="unfinished"):
        LatentCache(path)
    resumed = CountingEncoder()
    cache = _build(tmp_path / "cache", dataset, resumed)
    assert resumed.items == 23  # only the missing items
    full = _build(tmp_path / "full", dataset, CountingEncoder())
    assert torch.equal(cache.data[LATENT_KEY], full.data[LATENT_KEY])


def test_mismatched_cache_refused_with_fields_named(tmp_path, dataset):
    cache = _build(tmp_path / "cache", dataset, CountingEncoder())
    wrong = CacheKey("other-dataset", "toy-vae@1", (8, 16), 43)
    with pytest.raises(CacheMismatchError, match="dataset_fingerprint: cache has .* expected 'other-dataset'"):
        LatentCache(cache.path, expect=wrong)
    with pytest.raises(CacheMismatchError, match="resolution"):
        LatentCache(cache.path, expect=CacheKey(dataset.fingerprint, "toy-vae@1", (16, 32), 43))
    # damaged data files
    for f in (cache.path / "data").rglob("*.memmap"):
        f.write_bytes(b"")
    with pytest.raises(CacheMismatchError, match="cannot load"):
        LatentCache(cache.path)


def test_latents_feed_the_replay_buffer_without_images(tmp_path, dataset):
    cache = _build(tmp_path / "cache", dataset, CountingEncoder())
    rb = dataset.replay_buffer(batch_size=5, keys=[("vla_action", "chunk"), "action_is_pad"], extra=cache.data)
    batch = rb.sample()
    assert IMAGE_KEY not in batch.keys(True)
    assert torch.equal(batch[LATENT_KEY], cache.data[LATENT_KEY][batch["index"]])


def test_text_cache_per_task(tmp_path, dataset):
    def text_encoder(prompts):
        n = len(prompts)
        mask = torch.zeros(n, 6, dtype=torch.bool)
        for i, p in enumerate(prompts):
            mask[i, : min(6, len(p.split()))] = True
        return {TEXT_EMBEDS_KEY: torch.randn(n, 6, 3) * mask[..., None], TEXT_MASK_KEY: mask}

    cache = build_cache(tmp_path / "text", dataset.tasks, text_encoder, cache_id="qwen3-toy", dataset_fingerprint=dataset.fingerprint,
                        batch_size=1, progress=False)
    assert cache.data[TEXT_EMBEDS_KEY].shape == (2, 6, 3)
    rb = dataset.replay_buffer(batch_size=7, transform=GatherFromTable(cache.data))
    batch = rb.sample()
    assert torch.equal(batch[TEXT_MASK_KEY], cache.data[TEXT_MASK_KEY][batch["task_index"]])


def test_bad_encoder_output(tmp_path):
    with pytest.raises(ValueError, match="NaN"):
        build_cache(tmp_path, torch.zeros(4, 2), lambda x: x / 0 * 0, cache_id="nan", dataset_fingerprint="d", progress=False)
    with pytest.raises(ValueError, match="returned a batch of"):
        build_cache(tmp_path, torch.zeros(4, 2), lambda x: x[:1], cache_id="short", dataset_fingerprint="d", progress=False)


def test_killed_before_final_metadata_is_completed(tmp_path, dataset):
    cache = _build(tmp_path / "cache", dataset, CountingEncoder())
    meta = json.loads((cache.path / "cache_meta.json").read_text())
    del meta["files"]
    (cache.path / "cache_meta.json").write_text(json.dumps(meta))
    enc = CountingEncoder()
    again = _build(tmp_path / "cache", dataset, enc)
    assert enc.calls == 0 and again.data[LATENT_KEY].shape[0] == 43
