"""Inference precision of NowWAMActor: fp32, bf16, bf16 + fp32 residual/softmax (the authors' scored path).

Tolerance: on the tiny models (weights scrambled so that the image, the text
and every expert block reach the chunk), a bf16 mode stays within 3 % of the
largest fp32 output (measured: about 0.9 % for bf16, 0.6 % with the fp32
residual stream; bf16 keeps 8 mantissa bits, a relative step of 0.4 %).
"""
from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

import nowwam.modules.action_expert as action_expert_mod
import nowwam.modules.backbones.recording as recording_mod
from nowwam.modules.model import NowWAM
from nowwam.modules.policy import NowWAMActor
from nowwam.modules.precision import PRECISIONS, attention, fp32_softmax, fp32_softmax_enabled

TOLERANCE = 0.03
CASES = [("flux2", "generic"), ("flux2", "mirrored"), ("zimage", "generic"), ("zimage", "zimage")]


def scrambled(backbone: str, style: str) -> NowWAM:
    """A tiny model whose zero-initialised gates are opened, so its output depends on every input."""
    torch.manual_seed(0)
    model = NowWAM.tiny(backbone, expert_style=style).eval()
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            if p.ndim >= 2:
                p.copy_(torch.randn(p.shape, generator=gen) / p.shape[-1] ** 0.5)
            else:
                p.add_(0.1 * torch.randn(p.shape, generator=gen))
    return model


def inputs(model: NowWAM, backbone: str) -> TensorDict:
    gen = torch.Generator().manual_seed(3)
    latent = torch.randn((2, 128, 2, 4) if backbone == "flux2" else (2, 16, 4, 4), generator=gen)
    mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1]], dtype=torch.bool)
    return TensorDict({"observation": {
        "latent": latent, "state": torch.randn(2, 8, generator=gen), "text_mask": mask,
        "text_embeds": torch.randn(2, 5, model.backbone.text_dim, generator=gen)}}, [2])


def chunk(model: NowWAM, td: TensorDict, precision: str) -> torch.Tensor:
    actor = NowWAMActor(model, precision=precision, generator=torch.Generator().manual_seed(1))
    return actor(td.clone())["vla_action", "chunk"]


@pytest.mark.parametrize("backbone,style", CASES)
@pytest.mark.parametrize("precision", ["bf16", "bf16_fp32_residual"])
def test_bf16_modes_close_to_fp32(backbone, style, precision):
    model = scrambled(backbone, style)
    td = inputs(model, backbone)
    ref = chunk(copy.deepcopy(model), td, "fp32")
    moved = td.clone()
    moved["observation", "latent"] *= 2
    assert (chunk(copy.deepcopy(model), moved, "fp32") - ref).abs().max() > 1e-3  # the image reaches the chunk
    low = copy.deepcopy(model)
    out = chunk(low, td, precision)
    assert out.dtype == torch.float32 and out.shape == ref.shape
    assert all(p.dtype == torch.bfloat16 for p in low.parameters())  # weights really are bf16
    err = (out - ref).abs().max() / ref.abs().max()
    assert 0 < err < TOLERANCE, f"{precision}: relative error {err:.4f}"


def test_fp32_mode_unchanged():
    model = scrambled("flux2", "generic")
    td = inputs(model, "flux2")
    with torch.no_grad():
        obs = td["observation"]
        direct = model.act(obs["latent"], obs["text_embeds"], obs["text_mask"], obs["state"],
                           generator=torch.Generator().manual_seed(1))
    assert torch.equal(chunk(model, td, "fp32"), direct)
    assert all(p.dtype == torch.float32 for p in model.parameters())


@pytest.mark.parametrize("backbone,style", [("flux2", "mirrored"), ("zimage", "zimage")])
@pytest.mark.parametrize("precision,stream", [("bf16", torch.bfloat16), ("bf16_fp32_residual", torch.float32)])
def test_residual_stream_dtype(backbone, style, precision, stream):
    model = scrambled(backbone, style)
    td = inputs(model, backbone)
    seen = []
    actor = NowWAMActor(model, precision=precision)
    tr = model.backbone.transformer
    blocks = ([*tr.transformer_blocks, *tr.single_transformer_blocks] if backbone == "flux2"
              else [*tr.noise_refiner, *tr.context_refiner, *tr.layers]) + [*model.expert.blocks]
    for block in blocks:
        block.register_forward_pre_hook(lambda mod, args, kwargs: seen.append(
            (kwargs.get("hidden_states", args[0] if args else None)).dtype), with_kwargs=True)
    actor(td)
    assert len(seen) == len(blocks) and set(seen) == {stream}
    # the hooks that hold the residual stream in fp32 are removed after the call
    assert not any(m._forward_hooks for m in model.modules())


@pytest.mark.parametrize("backbone", ["flux2", "zimage"])
def test_fp32_softmax_reaches_every_attention(backbone, monkeypatch):
    model = scrambled(backbone, "generic")
    td = inputs(model, backbone)
    calls = {"backbone": [], "expert": []}

    def spy(where, fn):
        def wrapped(*args, **kwargs):
            calls[where].append(fp32_softmax_enabled())
            return fn(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(recording_mod, "attention", spy("backbone", attention))
    monkeypatch.setattr(action_expert_mod, "attention", spy("expert", attention))
    NowWAMActor(model, precision="bf16_fp32_residual")(td)
    tr = model.backbone.transformer
    n_backbone = model.backbone.num_layers + (len(tr.noise_refiner) + len(tr.context_refiner) if backbone == "zimage" else 0)
    assert calls["backbone"] == [True] * n_backbone
    assert calls["expert"] == [True] * len(model.expert.blocks)
    calls["backbone"].clear(), calls["expert"].clear()
    NowWAMActor(copy.deepcopy(model), precision="bf16")(td)
    assert calls["backbone"] == [] and calls["expert"] == [False] * len(model.expert.blocks)  # plain SDPA/dispatch


def test_fp32_softmax_attention_matches_float_reference():
    gen = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 3, 7, 8, generator=gen) for _ in range(3))
    mask = torch.ones(2, 1, 1, 7, dtype=torch.bool)
    mask[0, ..., 5:] = False
    ref = torch.nn.functional.scaled_dot_product_attention(q.double(), k.double(), v.double(), attn_mask=mask)
    with fp32_softmax():
        out = attention(q.bfloat16(), k.bfloat16(), v.bfloat16(), mask)
        exact = attention(q, k, v, mask)
    assert out.dtype == torch.bfloat16 and not fp32_softmax_enabled()
    assert torch.allclose(exact.double(), ref, atol=1e-5)
    assert (out.double() - ref).abs().max() < 0.05  # bf16 inputs, fp32 softmax


def test_bad_precision_named():
    with pytest.raises(ValueError, match=r"precision must be one of .*'fp16'"):
        NowWAMActor(NowWAM.tiny(), precision="fp16")
    assert PRECISIONS == ("fp32", "bf16", "bf16_fp32_residual")


@pytest.mark.parametrize("precision", PRECISIONS)
def test_every_precision_compiles_to_one_graph(precision):
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    model = scrambled("flux2", "generic")
    td = inputs(model, "flux2")
    eager = NowWAMActor(copy.deepcopy(model), precision=precision)
    compiled = NowWAMActor(model, precision=precision).compile(backend="eager")  # fullgraph: no break allowed
    for _ in range(3):
        torch.manual_seed(5)
        got = compiled(td.clone())["vla_action", "chunk"]
    torch.manual_seed(5)
    want = eager(td.clone())["vla_action", "chunk"]
    assert counters["stats"]["unique_graphs"] == 1  # the precision context causes no recompilation
    assert torch.allclose(got, want, atol=1e-2 if precision != "fp32" else 1e-5)
