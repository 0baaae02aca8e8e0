"""Tests of nowwam.modules.encoders.text (tiny random Qwen3 + locally trained tokenizer)."""
from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from diffusers.pipelines.flux2.pipeline_flux2_klein import Flux2KleinPipeline
from diffusers.pipelines.z_image.pipeline_z_image import ZImagePipeline
from tensordict import NonTensorStack, TensorDict
from transformers import Qwen3ForCausalLM

from nowwam.keys import INSTRUCTION_KEY, TEXT_EMBEDS_KEY, TEXT_MASK_KEY
from nowwam.modules.encoders import (
    DEFAULT_PROMPT_TEMPLATE,
    Qwen3TextEncoder,
    TextEncoderModule,
    build_tiny_tokenizer,
)

SHORT = "open the drawer"
L = 48  # fits the template plus LONG with the word-level tokenizer
LONG = "pick up the black bowl between the plate and the ramekin and place it on the plate"


class CallCounter:
    """Counts forward calls of a module and records their batch sizes."""

    def __init__(self, module: torch.nn.Module) -> None:
        self.batches: list[int] = []
        self.handle = module.register_forward_hook(self._hook, with_kwargs=True)

    def _hook(self, module, args, kwargs, output):
        self.batches.append(kwargs["input_ids"].shape[0])

    @property
    def calls(self) -> int:
        return len(self.batches)


def _n_tokens(enc: Qwen3TextEncoder, instruction: str) -> int:
    return len(enc.tokenizer(enc.format_prompt(instruction))["input_ids"])


@pytest.fixture
def enc() -> Qwen3TextEncoder:
    return Qwen3TextEncoder.tiny(max_length=L)


def test_shapes_and_defaults():
    enc = Qwen3TextEncoder.tiny()
    assert enc.max_length == 128 and enc.prompt_template == DEFAULT_PROMPT_TEMPLATE
    assert enc.hidden_layers == (1, 2, 3) and enc.embed_dim == 3 * 32
    embeds, mask = enc.encode([SHORT, LONG, SHORT])
    assert embeds.shape == (3, 128, 96) and embeds.dtype == torch.float32
    assert mask.shape == (3, 128) and mask.dtype == torch.bool
    assert torch.equal(embeds[0], embeds[2])


def test_padding_mask(enc):
    embeds, mask = enc.encode([SHORT, LONG])
    n_short, n_long = _n_tokens(enc, SHORT), _n_tokens(enc, LONG)
    assert n_short < n_long < enc.max_length
    assert mask.sum(-1).tolist() == [n_short, n_long]
    # Right padding: the valid tokens are a prefix.
    for row, n in zip(mask, (n_short, n_long)):
        assert row[:n].all() and not row[n:].any()
    assert (embeds[~mask] == 0).all()
    assert (embeds[mask].abs().sum(-1) > 0).all()


def test_truncation():
    enc = Qwen3TextEncoder.tiny(max_length=8)
    embeds, mask = enc.encode([LONG])
    assert embeds.shape == (1, 8, 96) and mask.all()


def test_matches_flux2_pipeline_prompt_embeds():
    torch.manual_seed(0)
    tok = build_tiny_tokenizer()
    lm = Qwen3ForCausalLM(Qwen3TextEncoder.tiny(tokenizer=tok).model.config).eval()
    enc = Qwen3TextEncoder(lm, tok, max_length=24, hidden_layers=(1, 2, 3), prompt_template="{task}", use_chat_template=True)
    prompts = [SHORT, LONG]
    with torch.no_grad():
        ref = Flux2KleinPipeline._get_qwen3_prompt_embeds(
            lm, tok, list(prompts), max_sequence_length=24, hidden_states_layers=(1, 2, 3)
        )
    embeds, mask = enc.encode(prompts)
    assert ref.shape == embeds.shape
    torch.testing.assert_close(embeds[mask], ref[mask])  # the pipeline leaves padded rows as they come
    assert not torch.allclose(ref[~mask], torch.zeros_like(ref[~mask]))


def test_matches_zimage_pipeline_prompt_embeds():
    base = Qwen3TextEncoder.tiny()
    enc = Qwen3TextEncoder(
        base.model, base.tokenizer, max_length=24, hidden_layers=(-2,), prompt_template="{task}",
        use_chat_template=True, chat_template_kwargs={"enable_thinking": True},
    )
    fake = SimpleNamespace(tokenizer=base.tokenizer, text_encoder=base.model, _execution_device=torch.device("cpu"))
    with torch.no_grad():
        ref = ZImagePipeline._encode_prompt(fake, [SHORT, LONG], max_sequence_length=24)
    embeds, mask = enc.encode([SHORT, LONG])
    assert embeds.shape == (2, 24, 32)
    for i in range(2):
        torch.testing.assert_close(embeds[i][mask[i]], ref[i])


def test_layer_selection(enc):
    tok, model = enc.tokenizer, enc.model
    single = {k: Qwen3TextEncoder(model, tok, max_length=L, hidden_layers=(k,)) for k in (1, 2, 3, -1, -2)}
    assert single[1].embed_dim == 32
    embeds, mask = enc.encode([LONG])
    parts = [single[k].encode([LONG])[0] for k in (1, 2, 3)]
    torch.testing.assert_close(embeds, torch.cat(parts, -1))  # layer-major feature order
    assert not torch.allclose(parts[0], parts[1])
    torch.testing.assert_close(single[3].encode([LONG])[0], single[-1].encode([LONG])[0])
    torch.testing.assert_close(single[2].encode([LONG])[0], single[-2].encode([LONG])[0])
    two = Qwen3TextEncoder(model, tok, max_length=L, hidden_layers=(0, 3))
    assert two.encode([SHORT])[0].shape[-1] == 64


def test_cache_skips_the_model(enc):
    counter = CallCounter(enc.model)
    first, first_mask = enc.encode([SHORT, LONG, SHORT])
    assert counter.batches == [2]  # duplicates are encoded once
    again, again_mask = enc.encode([LONG, SHORT])
    assert counter.calls == 1
    assert torch.equal(again, first[[1, 0]]) and torch.equal(again_mask, first_mask[[1, 0]])
    enc.encode(["turn on the stove", SHORT])
    assert counter.batches == [2, 1]
    assert set(enc.cached_instructions) == {SHORT, LONG, "turn on the stove"}
    enc.clear_cache()
    enc.encode([SHORT])
    assert counter.batches == [2, 1, 1]


def test_cache_matches_uncached(enc):
    uncached = Qwen3TextEncoder(enc.model, enc.tokenizer, max_length=L, hidden_layers=(1, 2, 3), cache=False)
    counter = CallCounter(enc.model)
    a, am = uncached.encode([SHORT, LONG])
    b, bm = uncached.encode([SHORT])
    assert counter.calls == 2 and not uncached.cached_instructions
    enc.encode([LONG])
    c, cm = enc.encode([SHORT, LONG])
    torch.testing.assert_close(c, a)
    torch.testing.assert_close(b[0], a[0])
    assert torch.equal(cm, am) and torch.equal(bm[0], am[0])


def test_precompute(enc):
    counter = CallCounter(enc.model)
    items = [SHORT, LONG, SHORT, "turn on the stove", "put the cream cheese in the bowl"]
    table = enc.precompute(items, batch_size=3)
    assert counter.batches == [3, 1]
    assert list(table) == [SHORT, LONG, "turn on the stove", "put the cream cheese in the bowl"]
    e, m = table[LONG]
    assert e.shape == (L, 96) and m.shape == (L,) and m.sum() == _n_tokens(enc, LONG)
    embeds, _ = enc.encode([LONG, SHORT])
    assert counter.calls == 2
    assert torch.equal(embeds[0], e)
    with pytest.raises(ValueError, match="batch_size"):
        enc.precompute(items, batch_size=0)


def test_chat_template_changes_prompt(enc):
    chat = Qwen3TextEncoder(enc.model, enc.tokenizer, max_length=L, hidden_layers=(1,), use_chat_template=True)
    text = chat.format_prompt(SHORT)
    assert text.startswith("<|im_start|>user\n" + DEFAULT_PROMPT_TEMPLATE.format(task=SHORT))
    assert chat.encode([SHORT])[1].sum() > enc.encode([SHORT])[1].sum()
    plain = build_tiny_tokenizer()
    plain.chat_template = None
    with pytest.raises(ValueError, match="chat_template"):
        Qwen3TextEncoder(enc.model, plain, use_chat_template=True, hidden_layers=(1,))


def test_custom_template(enc):
    custom = Qwen3TextEncoder(enc.model, enc.tokenizer, max_length=L, hidden_layers=(1,), prompt_template="{task}")
    assert custom.format_prompt(SHORT) == SHORT
    assert custom.encode([SHORT])[1].sum() == 3


def test_save_and_from_pretrained(enc, tmp_path):
    enc.model.save_pretrained(tmp_path / "text_encoder")
    enc.tokenizer.save_pretrained(tmp_path / "tokenizer")
    loaded = Qwen3TextEncoder.from_pretrained(tmp_path, max_length=L, hidden_layers=(1, 2, 3))
    a, am = enc.encode([SHORT, LONG])
    b, bm = loaded.encode([SHORT, LONG])
    assert torch.equal(a, b) and torch.equal(am, bm)
    assert loaded.tokenizer(LONG)["input_ids"] == enc.tokenizer(LONG)["input_ids"]
    # Round trip through the wrapper's own writer, into a single folder.
    enc.save_pretrained(tmp_path / "flat", None, None)
    flat = Qwen3TextEncoder.from_pretrained(tmp_path / "flat", None, None, max_length=L, hidden_layers=(1, 2, 3))
    assert torch.equal(flat.encode([LONG])[0], a[1:])
    half = Qwen3TextEncoder.from_pretrained(tmp_path, dtype=torch.bfloat16, max_length=L, hidden_layers=(1, 2, 3))
    assert half.encode([SHORT])[0].dtype == torch.bfloat16


def test_from_pretrained_causal_lm_checkpoint(tmp_path):
    # The FLUX.2 klein pipeline stores a Qwen3ForCausalLM; we load its base model.
    tok = build_tiny_tokenizer()
    config = Qwen3TextEncoder.tiny(tokenizer=tok).model.config
    torch.manual_seed(1)
    lm = Qwen3ForCausalLM(config).eval()
    lm.save_pretrained(tmp_path / "text_encoder")
    tok.save_pretrained(tmp_path / "tokenizer")
    loaded = Qwen3TextEncoder.from_pretrained(tmp_path, max_length=L, hidden_layers=(1, 2, 3))
    direct = Qwen3TextEncoder(lm, tok, max_length=L, hidden_layers=(1, 2, 3))
    assert torch.equal(loaded.encode([LONG])[0], direct.encode([LONG])[0])


def test_from_pretrained_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="text encoder"):
        Qwen3TextEncoder.from_pretrained(tmp_path)
    (tmp_path / "text_encoder").mkdir()
    with pytest.raises(FileNotFoundError, match="tokenizer"):
        Qwen3TextEncoder.from_pretrained(tmp_path)


def test_deterministic():
    a = Qwen3TextEncoder.tiny(max_length=16).encode([SHORT])[0]
    b = Qwen3TextEncoder.tiny(max_length=16).encode([SHORT])[0]
    c = Qwen3TextEncoder.tiny(max_length=16, seed=1).encode([SHORT])[0]
    assert torch.equal(a, b) and not torch.allclose(a, c)


def test_encode_errors(enc):
    with pytest.raises(ValueError, match="empty"):
        enc.encode([])
    with pytest.raises(TypeError, match="instruction 1 is a int"):
        enc.encode([SHORT, 3])
    with pytest.raises(TypeError, match="NoneType"):
        enc.encode([None])
    with pytest.raises(TypeError, match="list"):
        enc.encode(SHORT)
    bare = Qwen3TextEncoder(enc.model, enc.tokenizer, hidden_layers=(1,), prompt_template="{task}")
    with pytest.raises(ValueError, match="no token"):
        bare.encode([""])


def test_constructor_errors(enc):
    with pytest.raises(ValueError, match="hidden_layers"):
        Qwen3TextEncoder(enc.model, enc.tokenizer, hidden_layers=(4,))
    with pytest.raises(ValueError, match="hidden_layers"):
        Qwen3TextEncoder(enc.model, enc.tokenizer, hidden_layers=())
    with pytest.raises(ValueError, match="task"):
        Qwen3TextEncoder(enc.model, enc.tokenizer, hidden_layers=(1,), prompt_template="no field")
    with pytest.raises(ValueError, match="max_length"):
        Qwen3TextEncoder(enc.model, enc.tokenizer, hidden_layers=(1,), max_length=0)
    with pytest.raises(TypeError, match="Qwen3Model"):
        Qwen3TextEncoder(torch.nn.Linear(2, 2), enc.tokenizer)
    no_pad = build_tiny_tokenizer()
    no_pad.pad_token = None
    with pytest.raises(ValueError, match="pad token"):
        Qwen3TextEncoder(enc.model, no_pad, hidden_layers=(1,))


class TestTextEncoderModule:
    def test_stack(self, enc):
        module = TextEncoderModule(enc)
        assert module.in_keys == [INSTRUCTION_KEY] and module.out_keys == [TEXT_EMBEDS_KEY, TEXT_MASK_KEY]
        td = TensorDict({INSTRUCTION_KEY: NonTensorStack(SHORT, LONG)}, batch_size=[2])
        out = module(td)
        embeds, mask = enc.encode([SHORT, LONG])
        assert torch.equal(out[TEXT_EMBEDS_KEY], embeds) and torch.equal(out[TEXT_MASK_KEY], mask)

    def test_nested_batch(self, enc):
        td = TensorDict(batch_size=[2, 2])
        td[INSTRUCTION_KEY] = NonTensorStack(NonTensorStack(SHORT, LONG), NonTensorStack(LONG, "turn on the stove"))
        out = TextEncoderModule(enc)(td)
        assert out[TEXT_EMBEDS_KEY].shape == (2, 2, L, 96) and out[TEXT_MASK_KEY].shape == (2, 2, L)
        assert torch.equal(out[TEXT_EMBEDS_KEY][0, 1], out[TEXT_EMBEDS_KEY][1, 0])
        assert torch.equal(out[TEXT_EMBEDS_KEY][1, 1], enc.encode(["turn on the stove"])[0][0])

    def test_shared_string(self, enc):
        td = TensorDict(batch_size=[3])
        td.set_non_tensor(INSTRUCTION_KEY, SHORT)
        out = TextEncoderModule(enc, embeds_key="e", mask_key="m")(td)
        assert out["e"].shape == (3, L, 96)
        assert torch.equal(out["e"][2], enc.encode([SHORT])[0][0])

    def test_errors(self, enc):
        module = TextEncoderModule(enc)
        with pytest.raises(KeyError, match=INSTRUCTION_KEY):
            module(TensorDict(batch_size=[1]))
        td = TensorDict(batch_size=[2])
        td.set_non_tensor("task", [SHORT, LONG, SHORT])
        with pytest.raises(ValueError, match="3 instruction"):
            TextEncoderModule(enc, in_key="task")(td)
        with pytest.raises(TypeError, match="encode"):
            TextEncoderModule(torch.nn.Linear(2, 2))
