"""Per-rank batch slices (nowwam.batch_slice): the ranks' slices put together equal the one-process batch.

Built through the trainer's own ``local_batch`` with the real pipeline pieces:
the epoch sampler, the online augmentation + VAE encode, the cached-variant
pick and both noisers; each "rank" uses a fresh pipeline with the same seeds,
as a separate process would.
"""
import pytest
import torch
from torchrl.data import LazyTensorStorage, ReplayBuffer

from nowwam.batch_slice import BatchSlice, batch_slice, current_slice, draw_global
from nowwam.data import ImageAugment
from nowwam.data.online_augment import LATENT_VARIANTS_KEY, AugmentAndEncode, PickAugmentedVariant
from nowwam.keys import IMAGE_KEY, LATENT_KEY, WRIST_IMAGE_KEY
from nowwam.modules.encoders import Flux2LatentEncoder
from nowwam.training import EpochShuffleSampler
from tests.training.toy_run import make_trainer, toy_dataset

N, BATCH = 12, 8


def _trainer(tmp_path, mode: str, rank: int, world: int):
    transform = None
    if mode == "online":
        transform = AugmentAndEncode(Flux2LatentEncoder.tiny(), ImageAugment(generator=torch.Generator().manual_seed(3)),
                                     size=32)
    trainer = make_trainer(str(tmp_path / f"{mode}{rank}"), steps=3, overrides=(f"train.batch_size={BATCH}",),
                           batch_transform=transform)
    data = toy_dataset(trainer.model, N)
    g = torch.Generator().manual_seed(5)
    rb_transform = None
    if mode == "online":  # raw frames in the buffer, encoded per batch
        data = data.exclude(LATENT_KEY)
        data[IMAGE_KEY] = torch.randint(0, 256, (N, 3, 40, 40), dtype=torch.uint8, generator=g)
        data[WRIST_IMAGE_KEY] = torch.randint(0, 256, (N, 3, 40, 40), dtype=torch.uint8, generator=g)
    else:  # K cached latent variants per frame, one picked per sample
        data[LATENT_VARIANTS_KEY] = torch.randn(N, 3, *data[LATENT_KEY].shape[1:], generator=g)
        data = data.exclude(LATENT_KEY)
        rb_transform = PickAugmentedVariant(generator=torch.Generator().manual_seed(9))
    rb = ReplayBuffer(storage=LazyTensorStorage(N), sampler=EpochShuffleSampler(seed=7), batch_size=BATCH,
                      transform=rb_transform)
    rb.extend(data)
    trainer.rb = rb
    trainer.rank, trainer.world_size = rank, world  # what torchrun would give; local_batch only reads these
    return trainer


@pytest.mark.parametrize("mode", ["online", "cached"])
def test_the_ranks_slices_put_together_equal_the_one_process_batch(tmp_path, mode):
    whole = _trainer(tmp_path, mode, 0, 1)
    ranks = [_trainer(tmp_path, mode, r, 2) for r in range(2)]
    encoded = []  # rows each VAE call encodes: a rank encodes its slice only
    if mode == "online":
        for t in ranks:
            enc = t.batch_transform.encoder
            enc.encode = (lambda f: lambda x: (encoded.append(x.shape[0]), f(x))[1])(enc.encode)
    for step in range(3):  # several steps: the generators must advance as in one process
        expected = whole.local_batch()
        parts = [t.local_batch() for t in ranks]
        assert [p.shape[0] for p in parts] == [BATCH // 2] * 2
        got = torch.cat(parts)
        keys = sorted(expected.keys(True, True), key=str)
        assert keys == sorted(got.keys(True, True), key=str)
        for key in keys:
            a, b = expected.get(key), got.get(key)
            if torch.is_floating_point(a):
                torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5, msg=f"step {step}, {key}")
            else:
                assert torch.equal(a, b), (step, key)
        for t in (whole, *ranks):
            t.step += 1  # the per-step noise generator follows the step
    if mode == "online":
        assert encoded == [BATCH // 2] * 6, encoded


def test_each_rank_reads_only_its_rows(tmp_path):
    trainer = _trainer(tmp_path, "cached", 1, 2)
    sampler = trainer.rb.sampler
    reference = EpochShuffleSampler(seed=7).global_indices(N, BATCH)
    with batch_slice(4, 8, BATCH):
        idx, _ = sampler.sample(trainer.rb.storage, BATCH)
    assert torch.equal(idx, reference[4:8]) and sampler.draws == BATCH  # the position moved by the global batch


def test_draws_of_another_size_and_bad_slices():
    g = torch.Generator().manual_seed(0)
    with batch_slice(0, 2, 4) as sl:
        assert current_slice() == sl == BatchSlice(0, 2, 4)
        assert draw_global(lambda n: torch.rand(n, generator=g), 3).shape == (3,)  # not the sliced batch
    assert current_slice() is None
    with pytest.raises(ValueError, match="start < stop <= size"):
        BatchSlice(3, 2, 4)
