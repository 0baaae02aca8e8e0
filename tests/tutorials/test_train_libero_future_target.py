"""train_libero.py builds the future/past-target ablations' second stream from its own latent cache."""
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
from data_helpers import make_episode, write_lerobot  # noqa: E402
from test_tutorials import run  # noqa: E402

from nowwam.keys import LATENT_KEY, TARGET_LATENT_KEY  # noqa: E402


@pytest.fixture(scope="module")
def tutorial(train_libero):
    return train_libero


def _buffer(tutorial, monkeypatch, tmp_path, *overrides):
    from tensordict import TensorDict

    from nowwam.data import MinMaxNormalize, load_datasets
    from nowwam.keys import ACTION_CHUNK_KEY, ACTION_KEY, STATE_KEY, TEXT_EMBEDS_KEY, TEXT_MASK_KEY

    root = write_lerobot(tmp_path / "ds", [(make_episode(7, 0, size=64), "pick"), (make_episode(5, 1, size=64), "place")])
    monkeypatch.setattr(sys, "argv", ["train_libero.py", "--dataset", str(root), "--cache", str(tmp_path / "c"),
                                      "--no-pocket", *overrides])
    args, rest = tutorial.parse_args()
    cfg = tutorial.make_config(args, rest)
    ds = load_datasets([root], tmp_path / "frames", chunk_size=cfg.model.chunk_size, gripper="none")
    image_enc, text_enc = tutorial.encoder_spec(args, cfg.model.backbone).build()
    embeds, mask = text_enc.encode(list(ds.tasks))
    table = TensorDict({TEXT_EMBEDS_KEY: embeds, TEXT_MASK_KEY: mask}, [len(ds.tasks)])
    norm = MinMaxNormalize.from_dataset(ds, {ACTION_CHUNK_KEY: ACTION_KEY, STATE_KEY: STATE_KEY})
    return ds, tutorial.training_buffer(args, cfg, ds, image_enc, table, norm)


@pytest.mark.parametrize("target, offset", [("future", 3), ("past", 2)])
def test_target_latent_is_the_offset_frame_of_the_same_episode(tutorial, monkeypatch, tmp_path, target, offset):
    ds, (rb, transform, _) = _buffer(tutorial, monkeypatch, tmp_path, f"loss.visual_target={target}",
                                     f"loss.target_offset={offset}")
    assert transform is None
    stored = rb[:]  # every row of the storage, in order
    lat, tgt = stored[LATENT_KEY], stored[TARGET_LATENT_KEY]
    step = offset if target == "future" else -offset
    for ep in ds.episodes:
        s, t = ep["start"], ep["length"]
        for i in range(s, s + t):
            j = min(max(i + step, s), s + t - 1)
            torch.testing.assert_close(tgt[i], lat[j], rtol=0, atol=0)
    assert not torch.equal(tgt, lat)  # the frames differ, so a copy of the current latent would fail above
    assert TARGET_LATENT_KEY in rb.sample(4).keys(True, True)


def test_current_target_stores_no_second_stream(tutorial, monkeypatch, tmp_path):
    _, (rb, _, _) = _buffer(tutorial, monkeypatch, tmp_path)
    assert TARGET_LATENT_KEY not in rb[:].keys(True, True)


def test_future_target_with_augmentation_is_refused_by_name(tutorial, monkeypatch, tmp_path):
    with pytest.raises(SystemExit, match="needs data.augment=none"):
        _buffer(tutorial, monkeypatch, tmp_path, "loss.visual_target=future", "loss.target_offset=16", "--augment", "online")


def test_future_target_trains_end_to_end(tmp_path):
    root = write_lerobot(tmp_path / "ds", [(make_episode(20, 0, size=64), "pick the cup")])
    out = run("train_libero.py", "--dataset", str(root), "--gripper", "none", "--no-pocket", "--eval-episodes", "0", "--cache", str(tmp_path / "c"),
              "--out", str(tmp_path / "out"), "loss.visual_target=future", "loss.target_offset=16",
              "train.steps=2", "train.ckpt_every=2")
    assert "[data] visual target: the latent 16 frames ahead (clamped to the episode)" in out
    assert list((tmp_path / "out" / "checkpoints").glob("*.pt"))
