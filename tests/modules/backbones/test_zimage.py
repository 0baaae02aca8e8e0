"""Z-Image backbone: recording parity, conventions, padding, target stream, pruning, save/load."""
from __future__ import annotations

import copy

import pytest
import torch
import torch.nn.functional as F
from diffusers import ZImageTransformer2DModel
from diffusers.models.embeddings import apply_rotary_emb
from diffusers.models.transformers.transformer_z_image import ZSingleStreamAttnProcessor

from nowwam.modules.backbones import BACKBONES, KVRecorder, ZImageBackbone, insert_state_token, make_backbone, prune_zimage
from nowwam.modules.backbones.recording import RecordingZImageAttnProcessor
from nowwam.modules.backbones.zimage import TINY_ZIMAGE_CONFIG, attention_modules
from nowwam.modules.model import NowWAM

TEXT_DIM = TINY_ZIMAGE_CONFIG["cap_feat_dim"]


@pytest.fixture
def backbone() -> ZImageBackbone:
    torch.manual_seed(0)
    return ZImageBackbone.tiny(state_dim=8).eval()


def inputs(b=2, length=7, h=4, w=6, seed=1, valid=(4, 7)):
    g = torch.Generator().manual_seed(seed)
    latent = torch.randn(b, 16, h, w, generator=g)
    text = torch.randn(b, length, TEXT_DIM, generator=g)
    mask = torch.arange(length)[None] < torch.tensor(valid)[:, None]
    sigma = torch.tensor([0.2, 0.9])[:b]
    state = torch.randn(b, 8, generator=g)
    return latent, text, mask, sigma, state


def stock_copy(bb: ZImageBackbone) -> ZImageBackbone:
    """Same weights, every attention processor replaced by the stock one."""
    ref = copy.deepcopy(bb)
    for m in attention_modules(ref.transformer).values():
        m.set_processor(ZSingleStreamAttnProcessor())
    return ref


def test_registered_and_processors_installed(backbone):
    assert BACKBONES["zimage"] is ZImageBackbone and make_backbone("zimage").family == "zimage"
    procs = {n: m.processor for n, m in attention_modules(backbone.transformer).items()}
    main = [n for n in procs if n.startswith("layers.")]
    assert len(main) == backbone.num_layers == 3
    for name, proc in procs.items():
        assert isinstance(proc, RecordingZImageAttnProcessor), name
        # only the main layers share the backbone's slot; the refiners' slot is never filled
        recording = proc.slot is backbone._slot
        assert recording == name.startswith("layers."), name
        if recording:
            assert proc.layer_index == int(name.split(".")[1])
    assert (backbone.num_heads, backbone.head_dim, backbone.text_dim, backbone.latent_channels) == (2, 32, TEXT_DIM, 16)


def test_stock_forward_bit_exact_with_recording_processors(backbone):
    # the recording processors leave diffusers' own forward untouched, including
    # its 32-padding and variable-length captions (and they record nothing outside a backbone pass)
    ref = stock_copy(backbone)
    g = torch.Generator().manual_seed(0)
    xs = [torch.randn(16, 1, 4, 6, generator=g) for _ in range(2)]
    caps = [torch.randn(n, TEXT_DIM, generator=g) for n in (5, 40)]
    t = torch.tensor([0.3, 0.7])
    out = backbone.transformer(xs, t, caps, return_dict=False)[0]
    exp = ref.transformer(xs, t, caps, return_dict=False)[0]
    assert all(torch.equal(a, b) for a, b in zip(out, exp))


@pytest.mark.parametrize("target", [False, True])
def test_wrapper_bit_exact_vs_stock_processors(backbone, target):
    latent, text, mask, sigma, state = inputs()
    tgt = torch.randn_like(latent) if target else None
    out = backbone(latent, text, mask, sigma, state, target_latent=tgt)
    ref = stock_copy(backbone)
    txt, m = insert_state_token(text, mask, ref.state_proj(state))
    velocity, ctx_mask, n_txt = ref._run(latent, txt, m, sigma, tgt, KVRecorder(), True)
    assert torch.equal(out.velocity, velocity)
    assert torch.equal(out.context_mask, ctx_mask) and out.text_length == n_txt == 8


def test_records_are_post_rope_keys_values(backbone):
    latent, text, mask, sigma, state = inputs()
    seen = {}

    def hook(module, args, kwargs):
        seen.update(x=args[0], mask=kwargs["attention_mask"], freqs=kwargs["freqs_cis"])

    attn = backbone.transformer.layers[1].attention
    handle = attn.register_forward_pre_hook(hook, with_kwargs=True)
    out = backbone(latent, text, mask, sigma, state, debug=True)
    handle.remove()

    def rot(x):  # Z-Image's complex RoPE (stock processor)
        xc = torch.view_as_complex(x.float().reshape(*x.shape[:-1], -1, 2))
        return torch.view_as_real(xc * seen["freqs"].unsqueeze(2)).flatten(3).type_as(x)

    x = seen["x"]
    q = rot(attn.norm_q(attn.to_q(x).unflatten(-1, (attn.heads, -1))))
    k = rot(attn.norm_k(attn.to_k(x).unflatten(-1, (attn.heads, -1))))
    v = attn.to_v(x).unflatten(-1, (attn.heads, -1))
    rec = out.records[1]
    assert torch.equal(rec.query, q) and torch.equal(rec.key, k) and torch.equal(rec.value, v)
    sdpa = F.scaled_dot_product_attention(
        q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=seen["mask"][:, None, None, :]
    ).transpose(1, 2)
    torch.testing.assert_close(rec.output, sdpa)
    # in NowWAM mode the backbone's key mask is exactly the context mask, and the context is the record
    assert torch.equal(seen["mask"], out.context_mask)
    assert torch.equal(out.context[1][0], rec.key) and torch.equal(out.context[1][1], rec.value)


def test_velocity_convention_matches_stock_model():
    # 32 text tokens and 4x8 = 32 image tokens: the stock model adds no padding, so the
    # wrapper must equal ZImagePipeline's call: t = 1 - sigma, velocity = -output
    torch.manual_seed(0)
    bb = ZImageBackbone.tiny(state_dim=None).eval()
    g = torch.Generator().manual_seed(3)
    latent = torch.randn(2, 16, 8, 16, generator=g)
    text = torch.randn(2, 32, TEXT_DIM, generator=g)
    mask = torch.ones(2, 32, dtype=torch.bool)
    sigma = torch.tensor([0.15, 0.8])
    out = bb(latent, text, mask, sigma)
    stock = bb.transformer(list(latent.unsqueeze(2).unbind(0)), 1 - sigma, list(text.unbind(0)), return_dict=False)[0]
    stock = torch.stack(stock).squeeze(2)
    torch.testing.assert_close(out.velocity, -stock, rtol=1e-5, atol=1e-5)
    # the comparison discriminates: the un-negated output and t = sigma are far off
    assert not torch.allclose(out.velocity, stock, atol=1e-3)
    wrong_t = torch.stack(bb.transformer(list(latent.unsqueeze(2).unbind(0)), sigma, list(text.unbind(0)),
                                         return_dict=False)[0]).squeeze(2)
    assert not torch.allclose(out.velocity, -wrong_t, atol=1e-3)


def test_padding_does_not_leak(backbone):
    latent, text, mask, sigma, state = inputs(valid=(3, 7))
    out = backbone(latent, text, mask, sigma, state)
    # context = [text + state | image], padded text positions masked, no 32-pad tokens in it
    n_img = (4 // 2) * (6 // 2)
    assert out.context[0][0].shape == (2, 8 + n_img, 2, 32)
    assert out.context_mask[:, :8].sum(-1).tolist() == [4, 8] and out.context_mask[:, 8:].all()
    # change the padded text features and the model's (unused) 32-pad tokens
    text2 = torch.where(mask[..., None], text, torch.randn_like(text) * 100)
    bb2 = copy.deepcopy(backbone)
    with torch.no_grad():
        bb2.transformer.x_pad_token.normal_()
        bb2.transformer.cap_pad_token.normal_()
    out2 = bb2(latent, text2, mask, sigma, state)
    assert torch.equal(out.velocity, out2.velocity)
    for (k, v), (k2, v2) in zip(out.context, out2.context):
        ok = out.context_mask[..., None, None]
        assert torch.equal(k * ok, k2 * ok) and torch.equal(v * ok, v2 * ok)
    # a sample's result does not depend on the other samples of the batch
    solo = backbone(latent[:1], text[:1], mask[:1], sigma[:1], state[:1])
    torch.testing.assert_close(solo.velocity, out.velocity[:1])


def test_target_stream_isolation(backbone):
    latent, text, mask, sigma, state = inputs()
    tgt = torch.randn_like(latent)
    out = backbone(latent, text, mask, sigma, state, target_latent=tgt, debug=True)
    out2 = backbone(latent, text, mask, sigma, state, target_latent=tgt + 1.0)
    n_ctx = 8 + 6
    assert out.velocity.shape == latent.shape and out.records[0].key.shape[1] == n_ctx + 6
    assert out.context[0][0].shape[1] == n_ctx == out.context_mask.shape[1]
    for (k, v), (k2, v2) in zip(out.context, out2.context):
        assert torch.equal(k, k2) and torch.equal(v, v2)
    assert not torch.allclose(out.velocity, out2.velocity)
    # the target reads the current image: changing it changes the target's velocity
    out3 = backbone(latent + 1.0, text, mask, sigma, state, target_latent=tgt)
    assert not torch.allclose(out.velocity, out3.velocity)


def test_rope_and_action_positions(backbone):
    ids = backbone.action_position_ids(16, offset=8)
    assert ids.shape == (16, 3) and ids[:, 1:].eq(0).all()
    # after the current image (ceil32(8) + 1 = 33) and the target slot (34)
    assert ids[:, 0].tolist() == list(range(35, 51))
    cos, sin = backbone.rope(ids)
    assert cos.shape == sin.shape == (16, backbone.head_dim)
    x = torch.randn(2, 16, backbone.num_heads, backbone.head_dim)
    freqs = backbone.transformer.rope_embedder(ids)
    ref = torch.view_as_real(torch.view_as_complex(x.reshape(*x.shape[:-1], -1, 2)) * freqs[None, :, None]).flatten(3)
    torch.testing.assert_close(apply_rotary_emb(x, (cos, sin), sequence_dim=1), ref)
    with pytest.raises(ValueError, match="axes_lens"):
        backbone.action_position_ids(16, offset=600)
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        backbone.rope(torch.zeros(4, 4, dtype=torch.long))


def test_pruning(backbone):
    layers = list(backbone.transformer.layers)
    m = prune_zimage(copy.deepcopy(backbone.transformer), keep_layers=[0, 2])
    assert m.config.n_layers == 2 and len(m.layers) == 2
    assert torch.equal(m.layers[1].attention.to_q.weight, layers[2].attention.to_q.weight)
    bb = ZImageBackbone(prune_zimage(ZImageTransformer2DModel(**TINY_ZIMAGE_CONFIG), keep_layers=1))
    assert bb.num_layers == 1 and len(bb(*inputs()).context) == 1
    for bad in (0, 4, [0, 0], [5], []):
        with pytest.raises(ValueError, match="keep_layers"):
            prune_zimage(ZImageTransformer2DModel(**TINY_ZIMAGE_CONFIG), keep_layers=bad)


@pytest.mark.parametrize("layout", ["bare", "pipeline"])
def test_save_load_round_trip(backbone, tmp_path, layout):
    pruned = ZImageBackbone(prune_zimage(copy.deepcopy(backbone.transformer), keep_layers=[1, 2]), state_dim=8)
    pruned.state_proj.load_state_dict(backbone.state_proj.state_dict())
    path = tmp_path / "zimage"
    pruned.save_pretrained(path if layout == "bare" else path / "transformer")
    loaded = ZImageBackbone.from_pretrained(path, state_dim=8)
    loaded.state_proj.load_state_dict(pruned.state_proj.state_dict())
    assert loaded.num_layers == 2 and loaded.transformer.config.n_layers == 2
    a, b = pruned(*inputs()), loaded(*inputs())
    assert torch.equal(a.velocity, b.velocity)
    assert all(torch.equal(x[0], y[0]) for x, y in zip(a.context, b.context))


def test_errors(backbone):
    latent, text, mask, sigma, state = inputs()
    with pytest.raises(ValueError, match="channels"):
        backbone(latent[:, :8], text, mask, sigma, state)
    with pytest.raises(ValueError, match="even"):
        backbone(latent[:, :, :3], text, mask, sigma, state)
    with pytest.raises(ValueError, match="text_embeds"):
        backbone(latent, text[..., :10], mask, sigma, state)
    with pytest.raises(ValueError, match="NaN"):
        backbone(latent, text, mask, sigma * float("nan"), state)
    with pytest.raises(TypeError, match="ZImageTransformer2DModel"):
        ZImageBackbone(torch.nn.Linear(2, 2))
    with pytest.raises(ValueError, match="patch_size=2"):
        ZImageBackbone.tiny(all_patch_size=(1,), all_f_patch_size=(1,))
    with pytest.raises(ValueError, match="axes_lens"):
        backbone(torch.randn(1, 16, 2, 200), text[:1], mask[:1], sigma[:1], state[:1])


def test_copy_records_and_checkpointing(backbone):
    latent, text, mask, sigma, state = inputs()
    ema = copy.deepcopy(backbone)  # EMA copies must record into their own pass
    assert len(ema(latent, text, mask, sigma, state).records) == 3
    ref = backbone(latent, text, mask, sigma, state)
    backbone.transformer.enable_gradient_checkpointing()
    backbone.train()
    out = backbone(latent, text, mask, sigma, state)
    torch.testing.assert_close(out.velocity, ref.velocity)
    (out.velocity.square().mean() + sum(k.square().mean() for k, _ in out.context)).backward()
    assert backbone.transformer.layers[0].attention.to_k.weight.grad is not None


def test_nowwam_tiny_zimage():
    model = NowWAM.tiny(backbone="zimage")
    bb = model.backbone
    assert model.expert.cfg.num_layers == bb.num_layers and model.expert.cfg.num_heads == bb.num_heads
    assert bb.default_expert_width == 1280
    latent, text, mask, sigma, state = inputs()
    out = model(latent, text, mask, sigma, state, torch.randn(2, 16, 7), torch.rand(2))
    assert out.velocity.shape == latent.shape and out.action_prediction.shape == (2, 16, 7)
    assert model.act(latent, text, mask, state).shape == (2, 16, 7)
