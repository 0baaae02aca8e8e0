"""The authors' Z-Image flavour: Z-Image-style expert blocks and the authors' position slots.

Every reference below is written from the description of the authors' public
Z-Image inference code (``nowwam/zimage.py`` of github.com/xmz111/NowWAM:
``ZImageActionBlock.prepare/finish``, ``ZImageActionExpert.pre_dit/post_dit``,
``ZImageVideoExpert.pre_dit``, ``ZImageMoT``), not from ours.
"""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from nowwam.modules import NowWAM, make_backbone
from nowwam.modules.action_expert_zimage import ZImageActionExpert, ZImageExpertConfig


def _rms(x, weight, eps=1e-5):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps) * weight


def _complex_rope(x, freqs):
    # the authors' _apply_rope: consecutive channel pairs times a complex frequency, [B, L, H, D]
    xc = torch.view_as_complex(x.float().reshape(*x.shape[:-1], -1, 2))
    return torch.view_as_real(xc * freqs.unsqueeze(2)).flatten(3).to(x.dtype)


def _reference_block(p, x, vec, freqs, ctx_k, ctx_v, ctx_mask, heads, eps):
    """One authors' ZImageActionBlock step, joined with the recorded context as their MoT does."""
    scale_msa, gate_msa, scale_mlp, gate_mlp = F.linear(vec, p["adaLN_modulation.weight"],
                                                        p["adaLN_modulation.bias"]).chunk(4, dim=-1)
    xn = _rms(x, p["attention_norm1.weight"], eps) * (1.0 + scale_msa[:, None])
    shape = (*xn.shape[:2], heads, -1)
    q = _complex_rope(_rms(F.linear(xn, p["to_q.weight"]).view(shape), p["norm_q.weight"], eps), freqs)
    k = _complex_rope(_rms(F.linear(xn, p["to_k.weight"]).view(shape), p["norm_k.weight"], eps), freqs)
    v = F.linear(xn, p["to_v.weight"]).view(shape)
    keys, values = torch.cat([ctx_k, k], 1), torch.cat([ctx_v, v], 1)
    mask = torch.cat([ctx_mask, torch.ones(x.shape[:2], dtype=torch.bool)], 1)[:, None, None, :]
    attn = F.scaled_dot_product_attention(q.transpose(1, 2), keys.transpose(1, 2), values.transpose(1, 2),
                                          attn_mask=mask).transpose(1, 2).flatten(2)
    x = x + gate_msa.tanh()[:, None] * _rms(F.linear(attn, p["to_out.weight"]), p["attention_norm2.weight"], eps)
    xn = _rms(x, p["ffn_norm1.weight"], eps) * (1.0 + scale_mlp[:, None])
    ff = F.linear(F.silu(F.linear(xn, p["w1.weight"])) * F.linear(xn, p["w3.weight"]), p["w2.weight"])
    return x + gate_mlp.tanh()[:, None] * _rms(ff, p["ffn_norm2.weight"], eps)


def _timestep_embedding(t, dim=256, max_period=10000):
    half = dim // 2
    freqs = torch.exp(-torch.log(torch.tensor(float(max_period))) * torch.arange(half, dtype=torch.float32) / half)
    args = t[:, None].float() * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def _scramble(module, seed=0):
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for prm in module.parameters():
            prm.copy_(torch.randn(prm.shape, generator=gen) / max(prm.shape[-1], 1) ** 0.5 + (prm.ndim == 1) * 1.0)
    return module


def test_tensor_names_and_shapes_at_the_authors_shape():
    # Z-Image-6B: 30 layers of 30 heads x 128; the authors' expert is 1280 wide (ZImageActionExpert defaults)
    with torch.device("meta"):
        expert = ZImageActionExpert(ZImageExpertConfig(num_layers=30, num_heads=30, head_dim=128, width=1280))
    h, inner, a = 1280, 3840, 7
    block = {"adaLN_modulation.weight": (4 * h, h), "adaLN_modulation.bias": (4 * h,),
             "to_q.weight": (inner, h), "to_k.weight": (inner, h), "to_v.weight": (inner, h),
             "to_out.weight": (h, inner), "norm_q.weight": (128,), "norm_k.weight": (128,),
             **{f"{n}.weight": (h,) for n in ("attention_norm1", "attention_norm2", "ffn_norm1", "ffn_norm2")},
             "w1.weight": (4 * h, h), "w2.weight": (h, 4 * h), "w3.weight": (4 * h, h)}
    want = {"action_encoder.weight": (h, a), "action_encoder.bias": (h,),
            "time_embedder.mlp.0.weight": (h, 256), "time_embedder.mlp.0.bias": (h,),
            "time_embedder.mlp.2.weight": (h, h), "time_embedder.mlp.2.bias": (h,),
            "head_modulation.1.weight": (2 * h, h), "head_modulation.1.bias": (2 * h,),
            "head.weight": (a, h), "head.bias": (a,),
            **{f"blocks.{i}.{k}": s for i in range(30) for k, s in block.items()}}
    got = {k: tuple(v.shape) for k, v in expert.state_dict().items()}
    assert got == want  # the authors' key names under mot.mixtures.action.*, shape for shape
    assert sum(p.numel() for p in expert.parameters()) == sum(torch.Size(s).numel() for s in want.values())


def test_block_matches_the_authors_block():
    bb = make_backbone("zimage", state_dim=None, rope_slots="table_end")
    cfg = ZImageExpertConfig.for_backbone(bb, width=24, chunk_size=4)
    expert = _scramble(ZImageActionExpert(cfg))
    gen = torch.Generator().manual_seed(1)
    b, n_ctx, heads, hd = 2, 6, bb.num_heads, bb.head_dim
    x = torch.randn(b, 4, 24, generator=gen)
    vec = torch.randn(b, 24, generator=gen)
    ctx_k, ctx_v = torch.randn(b, n_ctx, heads, hd, generator=gen), torch.randn(b, n_ctx, heads, hd, generator=gen)
    ctx_mask = torch.tensor([[1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1]], dtype=torch.bool)
    ids = bb.action_position_ids(4, 5)
    freqs = bb.transformer.rope_embedder(ids)[None].expand(b, -1, -1)  # complex, as their pre_dit
    ours = expert.blocks[1](x, vec, ctx_k, ctx_v, ctx_mask, bb.rope(ids))
    params = {k: v for k, v in expert.blocks[1].state_dict().items()}
    ref = _reference_block(params, x, vec, freqs, ctx_k, ctx_v, ctx_mask, heads, cfg.eps)
    assert torch.allclose(ours, ref, atol=1e-5), (ours - ref).abs().max()


def test_expert_matches_the_authors_pre_and_post_dit():
    bb = make_backbone("zimage", state_dim=None, rope_slots="table_end")
    cfg = ZImageExpertConfig.for_backbone(bb, width=24, chunk_size=4)
    expert = _scramble(ZImageActionExpert(cfg), seed=2)
    gen = torch.Generator().manual_seed(3)
    actions, t = torch.randn(2, 4, 7, generator=gen), torch.tensor([0.25, 1.0])
    ctx = [(torch.randn(2, 5, bb.num_heads, bb.head_dim, generator=gen),
            torch.randn(2, 5, bb.num_heads, bb.head_dim, generator=gen)) for _ in range(bb.num_layers)]
    mask = torch.ones(2, 5, dtype=torch.bool)
    ids = bb.action_position_ids(4, 5)
    ours = expert(actions, t, ctx, mask, bb.rope(ids))
    sd = expert.state_dict()
    te = _timestep_embedding(t * 1000.0)
    vec = F.linear(F.silu(F.linear(te, sd["time_embedder.mlp.0.weight"], sd["time_embedder.mlp.0.bias"])),
                   sd["time_embedder.mlp.2.weight"], sd["time_embedder.mlp.2.bias"])
    x = F.linear(actions, sd["action_encoder.weight"], sd["action_encoder.bias"]) + vec[:, None]  # time added
    freqs = bb.transformer.rope_embedder(ids)[None].expand(2, -1, -1)
    for i, (k, v) in enumerate(ctx):
        p = {n[len(f"blocks.{i}."):]: w for n, w in sd.items() if n.startswith(f"blocks.{i}.")}
        x = _reference_block(p, x, vec, freqs, k, v, mask, bb.num_heads, cfg.eps)
    shift, scale = F.linear(F.silu(vec), sd["head_modulation.1.weight"], sd["head_modulation.1.bias"]).chunk(2, -1)
    ref = F.linear(F.layer_norm(x, (24,), eps=cfg.eps) * (1 + scale[:, None]) + shift[:, None],
                   sd["head.weight"], sd["head.bias"])
    assert torch.allclose(ours, ref, atol=1e-5), (ours - ref).abs().max()


def test_authors_slots():
    bb = make_backbone("zimage", rope_slots="table_end")  # tiny: axes_lens[0] = 512
    top = bb.transformer.config.axes_lens[0]
    assert bb.action_position_ids(16, 9).tolist() == [[top - 16 - 1 + k, 0, 0] for k in range(16)]
    assert bb.image_slot(129) == 130  # raw_cap_len + 1 (Z-Image-6B's 128 + proprio)
    assert make_backbone("zimage").image_slot(129) == 161  # ours: after the 32-padded caption
    with pytest.raises(ValueError, match="rope_slots must be one of"):
        make_backbone("zimage", rope_slots="edit_reference")
    with pytest.raises(ValueError, match="rope_slots must be one of"):
        make_backbone("flux2", rope_slots="table_end")


def test_authors_image_slot_reaches_the_image_tokens(monkeypatch):
    bb = make_backbone("zimage", state_dim=None, rope_slots="table_end")
    seen = []
    original = bb.image_ids
    monkeypatch.setattr(bb, "image_ids", lambda h, w, t, device=None: seen.append(t) or original(h, w, t, device))
    bb(torch.randn(1, 16, 4, 4), torch.randn(1, 5, 32), torch.ones(1, 5, dtype=torch.bool), torch.zeros(1))
    assert seen == [6]  # 5 text positions -> T = 5 + 1


@pytest.mark.parametrize("slots,refiner_sees_padding", [("sequence", False), ("table_end", True)])
def test_padded_text_inside_the_context_refiner(slots, refiner_sees_padding):
    torch.manual_seed(0)
    bb = make_backbone("zimage", state_dim=None, rope_slots=slots)
    lat, mask = torch.randn(1, 16, 4, 4), torch.tensor([[1, 1, 1, 0, 0]], dtype=torch.bool)
    text = torch.randn(1, 5, 32)
    other = text.clone()
    other[:, 3:] = torch.randn(1, 2, 32)  # only the padded positions change
    a = bb(lat, text, mask, torch.zeros(1)).context[0][0][:, :3]  # keys of the valid text in layer 0
    b = bb(lat, other, mask, torch.zeros(1)).context[0][0][:, :3]
    assert (not torch.allclose(a, b)) == refiner_sees_padding


def test_zimage_style_in_nowwam_and_config():
    model = NowWAM.from_config({"backbone": "zimage", "expert_style": "zimage", "rope_slots": "table_end",
                                "expert_width": 24, "chunk_size": 4})
    assert isinstance(model.expert, ZImageActionExpert) and model.backbone.rope_slots == "table_end"
    lat, txt = torch.randn(2, 16, 4, 4), torch.randn(2, 5, 32)
    out = model.act(lat, txt, torch.ones(2, 5, dtype=torch.bool), torch.randn(2, 8))
    assert out.shape == (2, 4, 7) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="expert_init='backbone' is not defined for expert_style='zimage'"):
        NowWAM(make_backbone("zimage"), expert_style="zimage", expert_init="backbone")
    with pytest.raises(ValueError, match="copies Z-Image's blocks"):
        NowWAM(make_backbone("flux2"), expert_style="zimage")
    with pytest.raises(ValueError, match="not a Z-Image layout"):
        NowWAM.from_config({"backbone": "zimage", "rope_slots": "edit_reference"})
