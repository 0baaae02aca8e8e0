"""``expert_init="backbone"`` against an independent re-computation of the authors' rule.

The rule (github xmz111/NowWAM, ``training/prepare.py`` and ``training/initialization.py``): every expert
tensor but the action encoder and the head is the backbone's tensor of the same name with each differing
dimension linearly resized *as a whole* (``align_corners=True``), then, for a matrix whose last (input)
dimension changed, multiplied by ``sqrt(orig_last / new_last)``; the action encoder and the whole head
(adaLN included) take a ``numpy.random.default_rng(seed)`` uniform ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``
draw in the order encoder weight ``(7, W)``, encoder bias, head linear ``(W, 7)``, head adaLN ``(W, 2W)``
(each ``.T``), with the head's modulation in (shift, scale) order and no head bias.

The reference below is written from that description: resizing is a matrix product with explicit
linear-interpolation weights (no ``F.interpolate``), and it never calls the code under test.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from nowwam.modules import NowWAM, make_backbone


def _interp_matrix(n: int, m: int) -> torch.Tensor:
    """``[m, n]`` weights of a linear resize n -> m keeping both end points."""
    w = torch.zeros(m, n, dtype=torch.float64)
    for i in range(m):
        pos = 0.0 if m == 1 else i * (n - 1) / (m - 1)
        lo = min(int(math.floor(pos)), n - 1)
        hi = min(lo + 1, n - 1)
        frac = pos - lo
        w[i, lo] += 1 - frac
        w[i, hi] += frac
    return w


def _reference(src: torch.Tensor, shape) -> torch.Tensor:
    t = src.double()
    if t.ndim == 2:
        t = _interp_matrix(t.shape[0], shape[0]) @ t @ _interp_matrix(t.shape[1], shape[1]).T
        if src.shape[1] != shape[1]:
            t = t * math.sqrt(src.shape[1] / shape[1])
    else:
        t = _interp_matrix(t.shape[0], shape[0]) @ t
    return t.float()


def _backbone_sources(tr):
    """Our expert's parameter name -> the backbone tensor it is initialised from (FLUX.2 names)."""
    te = tr.time_guidance_embed.timestep_embedder
    src = {"time_embed.linear_1.weight": te.linear_1.weight, "time_embed.linear_2.weight": te.linear_2.weight,
           "double_modulation.weight": tr.double_stream_modulation_img.linear.weight,
           "single_modulation.weight": tr.single_stream_modulation.linear.weight}
    for i, b in enumerate(tr.transformer_blocks):
        a = b.attn
        src[f"double_blocks.{i}.to_qkv.weight"] = torch.cat([a.to_q.weight, a.to_k.weight, a.to_v.weight])
        src[f"double_blocks.{i}.norm_q.weight"] = a.norm_q.weight
        src[f"double_blocks.{i}.norm_k.weight"] = a.norm_k.weight
        src[f"double_blocks.{i}.to_out.weight"] = a.to_out[0].weight
        src[f"double_blocks.{i}.ff_in.weight"] = b.ff.linear_in.weight
        src[f"double_blocks.{i}.ff_out.weight"] = b.ff.linear_out.weight
    for i, b in enumerate(tr.single_transformer_blocks):
        a = b.attn
        src[f"single_blocks.{i}.to_qkv_mlp.weight"] = a.to_qkv_mlp_proj.weight
        src[f"single_blocks.{i}.norm_q.weight"] = a.norm_q.weight
        src[f"single_blocks.{i}.norm_k.weight"] = a.norm_k.weight
        src[f"single_blocks.{i}.to_out.weight"] = a.to_out.weight
    return src


def _task_parameters(seed: int, width: int, action_dim: int):
    rng = np.random.default_rng(seed)

    def uniform(shape, fan_in):
        b = 1.0 / np.sqrt(fan_in)
        return torch.from_numpy(np.ascontiguousarray(rng.uniform(-b, b, size=shape).astype(np.float32)))

    enc_w = uniform((action_dim, width), action_dim).T
    enc_b = uniform((width,), action_dim)
    head_w = uniform((width, action_dim), width).T
    ada = uniform((width, 2 * width), width).T  # rows: (shift, scale)
    return enc_w, enc_b, head_w, ada


def test_every_tensor_matches_the_authors_rule():
    bb = make_backbone("flux2", mlp_ratio=3.0)  # width 32 (2 heads x 16), MLP 96, like klein's ratio 3
    model = NowWAM(bb, expert_style="mirrored", expert_init="backbone", expert_width=16, expert_seed=1234)
    e = model.expert
    sources = _backbone_sources(bb.transformer)
    mine = dict(e.named_parameters())
    io = {"action_in.weight", "action_in.bias", "action_out.weight", "action_out.bias", "out_modulation.weight"}
    assert set(mine) == set(sources) | io  # every tensor is covered by the check
    for name, src in sources.items():
        want = _reference(src.detach(), mine[name].shape)
        assert torch.allclose(mine[name], want, atol=2e-4, rtol=0), name  # float32 source positions in F.interpolate
    enc_w, enc_b, head_w, ada = _task_parameters(1234, 16, 7)
    assert torch.equal(e.action_in.weight, enc_w) and torch.equal(e.action_in.bias, enc_b)
    assert torch.equal(e.action_out.weight, head_w) and not e.action_out.bias.any()
    shift, scale = ada.chunk(2)
    assert torch.equal(e.out_modulation.weight, torch.cat([scale, shift]))  # ours is (scale, shift)


def test_the_fused_single_projection_is_resized_over_the_whole_dim():
    # expert q/k/v rows read a blend of the backbone's q/k/v and MLP rows: row 3*inner - 1 of the expert's
    # projection sits at position (3*inner - 1) * (n - 1) / (m - 1) of the backbone's rows
    bb = make_backbone("flux2", mlp_ratio=3.0)
    e = NowWAM(bb, expert_style="mirrored", expert_init="backbone", expert_width=16).expert
    src = bb.transformer.single_transformer_blocks[0].attn.to_qkv_mlp_proj.weight.detach()
    n, m = src.shape[0], e.single_blocks[0].to_qkv_mlp.weight.shape[0]
    assert (n, m) == (96 + 192, 96 + 128)
    zero_mlp = src.clone()
    zero_mlp[96:] = 0  # if the q/k/v rows were resized on their own, zeroing the MLP rows would not matter
    assert not torch.allclose(_reference(src, (m, 16))[:96], _reference(zero_mlp, (m, 16))[:96])
    assert torch.allclose(e.single_blocks[0].to_qkv_mlp.weight, _reference(src, (m, 16)), atol=2e-4)


@pytest.mark.parametrize("orig,new,factor", [(3072, 1024, math.sqrt(3)), (9216, 4096, 1.5),
                                             (12288, 7168, math.sqrt(12288 / 7168))])
def test_scale_is_sqrt_of_the_input_dims_ratio(orig, new, factor):
    from nowwam.modules.action_expert_mirrored import resize_like

    # the real-config factors: sqrt(3) for most tensors, 1.5 for ff_out, ~1.309 for the single blocks' to_out
    out = resize_like(torch.ones(3, orig), (3, new))
    assert torch.allclose(out, torch.full((3, new), factor))
    assert torch.allclose(resize_like(torch.ones(orig, 3), (new, 3)), torch.ones(new, 3))  # output dim only: no scale
    assert round(factor, 3) in (1.732, 1.5, 1.309)


def test_parameter_count_at_the_real_config_stays():
    from nowwam.modules.action_expert_mirrored import MirroredActionExpert, MirroredExpertConfig
    with torch.device("meta"):
        e = MirroredActionExpert(MirroredExpertConfig(num_double=5, num_single=10, num_heads=24, head_dim=128,
                                                      width=1024, mlp_hidden=4096, time_channels=256))
    assert 390_351_600 <= sum(p.numel() for p in e.parameters()) < 390_351_700


def _their_draw_with_proprio(seed: int, width: int, action_dim: int, state_dim: int, text_dim: int):
    """Their draw goes on after the head: the proprio encoder ``(S, D)`` transposed, then its bias ``(D,)``,
    both with fan-in ``S`` (the module docstring's rule, one generator for all six arrays)."""
    rng = np.random.default_rng(seed)

    def uniform(shape, fan_in):
        b = 1.0 / np.sqrt(fan_in)
        return torch.from_numpy(np.ascontiguousarray(rng.uniform(-b, b, size=shape).astype(np.float32)))

    expert = (uniform((action_dim, width), action_dim).T, uniform((width,), action_dim),
              uniform((width, action_dim), width).T, uniform((width, 2 * width), width).T)
    return expert, (uniform((state_dim, text_dim), state_dim).T, uniform((text_dim,), state_dim))


def test_the_proprio_encoder_takes_the_same_seeded_draw_after_the_head():
    bb = make_backbone("flux2", mlp_ratio=3.0)  # state_dim 8 -> the text width, like their Linear(8, 7680)
    model = NowWAM(bb, expert_style="mirrored", expert_init="backbone", expert_width=16, expert_seed=1234)
    proj = model.backbone.state_proj
    (enc_w, enc_b, head_w, _), (state_w, state_b) = _their_draw_with_proprio(1234, 16, 7, proj.in_features,
                                                                              proj.out_features)
    assert torch.equal(model.expert.action_in.weight, enc_w) and torch.equal(model.expert.action_out.weight, head_w)
    assert torch.equal(proj.weight, state_w) and torch.equal(proj.bias, state_b)  # tensor for tensor, not torch's init
    # only the authors' init draws it: a random expert leaves torch's default init of the projection alone
    torch.manual_seed(0)
    plain = NowWAM(make_backbone("flux2", mlp_ratio=3.0), expert_style="mirrored", expert_width=16, expert_seed=1234)
    torch.manual_seed(0)
    reference = make_backbone("flux2", mlp_ratio=3.0)
    assert torch.equal(plain.backbone.state_proj.weight, reference.state_proj.weight)


def test_the_authors_preset_brings_the_seed_1234_to_the_expert_and_the_proprio_encoder():
    from nowwam.training import build_model
    from nowwam.training.config import PRESETS

    cfg = PRESETS["libero_authors"]().model
    assert cfg.expert_init_seed == 1234
    # the preset's model at a tiny size: only the backbone's size changes, not how the expert is drawn
    cfg.pretrained, cfg.keep_double, cfg.keep_single, cfg.expert_width = None, None, None, 16
    cfg.tiny_kwargs = {"mlp_ratio": 3.0}
    model = build_model(cfg)
    proj = model.backbone.state_proj
    (enc_w, enc_b, _, _), (state_w, state_b) = _their_draw_with_proprio(1234, 16, 7, proj.in_features,
                                                                         proj.out_features)
    assert torch.equal(model.expert.action_in.weight, enc_w) and torch.equal(model.expert.action_in.bias, enc_b)
    assert torch.equal(proj.weight, state_w) and torch.equal(proj.bias, state_b)


def test_a_bad_init_seed_is_named():
    with pytest.raises(ValueError, match=r"init seed must be an int >= 0, got -1"):
        NowWAM(make_backbone("flux2"), expert_style="mirrored", expert_init="backbone", expert_width=16, expert_seed=-1)
