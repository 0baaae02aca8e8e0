"""Augmentation in the training path: online augment+encode, and the K-variant latent cache."""
from __future__ import annotations

import torch
from tensordict import TensorDict

from nowwam.data import ImageAugment, build_cache, build_frame_dataset
from nowwam.data.online_augment import (
    LATENT_VARIANTS_KEY,
    AugmentAndEncode,
    PickAugmentedVariant,
    augmented_frame_pixels,
)
from nowwam.keys import ACTION_KEY, IMAGE_KEY, LATENT_KEY, WRIST_IMAGE_KEY
from nowwam.modules.encoders import Flux2LatentEncoder
from nowwam.modules.encoders.image import concat_cameras


def _frames(n, seed):
    return torch.randint(0, 256, (n, 3, 16, 16), generator=torch.Generator().manual_seed(seed), dtype=torch.uint8)


def test_online_augmentation_encodes_augmented_frames():
    enc = Flux2LatentEncoder.tiny()
    td = TensorDict({IMAGE_KEY: _frames(6, 0), WRIST_IMAGE_KEY: _frames(6, 1)}, [6])
    plain = AugmentAndEncode(enc, None, size=16)(td.clone())
    aug = AugmentAndEncode(enc, ImageAugment(p=1.0, generator=torch.Generator().manual_seed(0)), size=16)(td.clone())
    assert IMAGE_KEY not in aug.keys(True)  # raw frames dropped after encoding
    ref = enc.encode(concat_cameras(td[IMAGE_KEY], td[WRIST_IMAGE_KEY], size=16))
    assert torch.allclose(plain[LATENT_KEY], ref, atol=1e-6)
    assert not torch.allclose(aug[LATENT_KEY], ref, atol=1e-3)
    # each call draws fresh augmentations
    again = AugmentAndEncode(enc, ImageAugment(p=1.0, generator=torch.Generator().manual_seed(1)), size=16)(td.clone())
    assert not torch.allclose(again[LATENT_KEY], aug[LATENT_KEY])


def test_cached_variants_are_seeded_fingerprinted_and_picked(tmp_path):
    eps = [({ACTION_KEY: torch.zeros(4, 2), IMAGE_KEY: _frames(4, 0), WRIST_IMAGE_KEY: _frames(4, 1)}, 0)]
    ds = build_frame_dataset(eps, total_frames=4, out_dir=tmp_path / "ds", tasks=["t"], fingerprint="f", chunk_size=2)
    aug, k = ImageAugment(), 3
    enc = Flux2LatentEncoder.tiny()
    pixels = augmented_frame_pixels(ds, 16, aug, k, seed=0)
    assert torch.equal(pixels(0, 6), pixels(0, 6))  # item-seeded: a rebuilt cache is identical
    kw = dict(cache_id=f"tiny:{aug.fingerprint()}:K{k}", dataset_fingerprint=ds.fingerprint, resolution=(16, 32),
              num_items=len(ds) * k, progress=False)
    cache = build_cache(tmp_path / "lat", pixels, enc.encode, **kw)
    other = build_cache(tmp_path / "lat", augmented_frame_pixels(ds, 16, ImageAugment(p=0.5), k),
                        enc.encode, **{**kw, "cache_id": f"tiny:{ImageAugment(p=0.5).fingerprint()}:K{k}"})
    assert cache.path != other.path  # another augmentation -> another cache
    variants = cache.data[LATENT_KEY].as_subclass(torch.Tensor).reshape(len(ds), k, *cache.data[LATENT_KEY].shape[1:])
    assert not torch.allclose(variants[:, 0], variants[:, 1])
    td = TensorDict({LATENT_VARIANTS_KEY: variants}, [len(ds)])
    picked = PickAugmentedVariant(generator=torch.Generator().manual_seed(0))(td)[LATENT_KEY]
    assert all(any(torch.equal(picked[i], variants[i, j]) for j in range(k)) for i in range(len(ds)))


def test_augmentation_random_state_round_trips_through_a_state_dict():
    aug = ImageAugment(generator=torch.Generator().manual_seed(0))
    aug.draw(5)
    state = aug.state_dict()
    a = aug.draw(7).side
    fresh = ImageAugment(generator=torch.Generator().manual_seed(123))
    fresh.load_state_dict(state)
    assert torch.equal(fresh.draw(7).side, a)  # resumed draws continue exactly
