"""A policy sent to a spawned worker pickles, and computes the same thing there (issue 24.2)."""
import multiprocessing as mp
import pickle

import torch
from tensordict import NonTensorData, TensorDict

from nowwam.keys import TEXT_EMBEDS_KEY
from nowwam.modules.encoders.text import Qwen3TextEncoder, TextEncoderModule


def _instruction_td():
    return TensorDict({"language_instruction": NonTensorData("open the top drawer of the cabinet")}, [])


def _embed_in_worker(blob, out):
    module = pickle.loads(blob)
    out.put(module(_instruction_td())[TEXT_EMBEDS_KEY].tolist())


def test_the_text_encoder_pickles_after_a_forward_and_gives_the_same_features():
    module = TextEncoderModule(Qwen3TextEncoder.tiny(max_length=16))
    expected = module(_instruction_td())[TEXT_EMBEDS_KEY]  # the forward installs transformers' capture hooks
    clone = pickle.loads(pickle.dumps(module))
    clone.encoder.clear_cache()
    torch.testing.assert_close(clone(_instruction_td())[TEXT_EMBEDS_KEY], expected, rtol=0, atol=0)
    assert clone.encoder.model.training == module.encoder.model.training


def test_a_spawned_worker_gets_a_working_copy():
    module = TextEncoderModule(Qwen3TextEncoder.tiny(max_length=16))
    expected = module(_instruction_td())[TEXT_EMBEDS_KEY]
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    worker = ctx.Process(target=_embed_in_worker, args=(pickle.dumps(module), out))
    worker.start()
    got = out.get(timeout=120)
    worker.join(30)
    assert worker.exitcode == 0
    torch.testing.assert_close(torch.tensor(got), expected, rtol=0, atol=0)


def test_weights_shipped_on_the_meta_device_are_assigned_not_copied():
    # TorchRL's multi-process collectors pickle the policy with meta weights and send the real ones after
    encoder = Qwen3TextEncoder.tiny(max_length=16)
    meta = pickle.loads(pickle.dumps(encoder.to("meta")))
    assert all(p.is_meta for p in meta.model.parameters())
