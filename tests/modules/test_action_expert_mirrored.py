"""The authors' mirrored action expert: size at the authors' shape, init from the backbone, mixed attention."""
from __future__ import annotations

import math

import pytest
import torch

from nowwam.modules import NowWAM, make_backbone
from nowwam.modules.action_expert_mirrored import MirroredActionExpert, MirroredExpertConfig, resize_dim


def test_parameter_count_at_the_authors_shape():
    with torch.device("meta"):
        expert = MirroredActionExpert(MirroredExpertConfig(num_double=5, num_single=10, num_heads=24, head_dim=128,
                                                           width=1024, mlp_hidden=4096, time_channels=256))
    n = sum(p.numel() for p in expert.parameters())
    assert 385e6 < n < 395e6  # the real config (klein-4B pruned to 5 + 10 blocks): about 390 M
    assert all(b is None for m in expert.modules() if isinstance(m, torch.nn.Linear) and m not in
               (expert.action_in, expert.action_out) for b in [m.bias])


def test_init_from_a_tiny_backbone_is_deterministic_per_seed():
    # every tensor against the authors' rule: tests/modules/test_expert_init_authors.py
    bb = make_backbone("flux2", mlp_ratio=3.0)  # width 32 (2 x 16), MLP 96
    e = NowWAM(bb, expert_style="mirrored", expert_init="backbone", expert_width=16, expert_seed=3).expert
    assert torch.equal(e.double_blocks[0].norm_q.weight, bb.transformer.transformer_blocks[0].attn.norm_q.weight)
    assert e.out_modulation.weight.abs().sum() > 0  # the head's adaLN: seeded uniform, not zero
    again = NowWAM(make_backbone("flux2", mlp_ratio=3.0), expert_style="mirrored", expert_init="backbone",
                   expert_width=16, expert_seed=3).expert
    assert torch.equal(again.action_in.weight, e.action_in.weight) and torch.equal(again.out_modulation.weight, e.out_modulation.weight)
    other = NowWAM(make_backbone("flux2", mlp_ratio=3.0), expert_style="mirrored", expert_init="backbone",
                   expert_width=16, expert_seed=4).expert
    assert not torch.equal(other.action_in.weight, e.action_in.weight)
    assert e.action_in.weight.abs().max() <= 1 / math.sqrt(7)


def test_resize_keeps_a_linear_ramp_linear():
    ramp = torch.arange(9.0).view(1, 9)
    assert torch.allclose(resize_dim(ramp, 1, 3), torch.tensor([[0.0, 4.0, 8.0]]))


def test_mirrored_expert_plugs_into_the_mixed_attention_and_trains():
    torch.manual_seed(0)
    model = NowWAM(make_backbone("flux2"), expert_style="mirrored", expert_init="backbone", expert_width=16)
    lat, txt = torch.randn(2, 128, 2, 4), torch.randn(2, 6, 48)
    mask, state = torch.tensor([[1, 1, 1, 1, 0, 0], [1] * 6]).bool(), torch.randn(2, 8)
    out = model(lat, txt, mask, torch.rand(2), state, torch.randn(2, 16, 7), torch.ones(2))
    assert out.action_prediction.shape == (2, 16, 7)
    out.action_prediction.square().mean().backward()
    assert model.expert.double_blocks[0].to_qkv.weight.grad.abs().sum() > 0
    # padded text keys are masked: changing them changes nothing
    txt2 = txt.clone()
    txt2[0, 4:] = 100.0
    a = model.act(lat, txt, mask, state, generator=torch.Generator().manual_seed(0))
    b = model.act(lat, txt2, mask, state, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(a, b, atol=1e-5)


def test_mirrored_needs_flux2_and_backbone_init_needs_mirrored():
    with pytest.raises(ValueError, match="Z-Image use the generic expert"):
        NowWAM(make_backbone("zimage"), expert_style="mirrored")
    with pytest.raises(ValueError, match="needs expert_style='mirrored'"):
        NowWAM(make_backbone("flux2"), expert_init="backbone")


def test_authors_rope_slots():
    bb = make_backbone("flux2", rope_slots="edit_reference")
    ids = bb.action_position_ids(4, 7)
    assert ids.tolist() == [[2, k, 0, 0] for k in range(4)]
    assert make_backbone("flux2").action_position_ids(2, 7).tolist() == [[0, 0, 0, 7], [0, 0, 0, 8]]
    # the current image sits at T=10: same tokens, different positions -> different velocity
    torch.manual_seed(0)
    lat, txt, mask = torch.randn(1, 128, 2, 4), torch.randn(1, 3, 48), torch.ones(1, 3, dtype=torch.bool)
    seq = make_backbone("flux2", state_dim=None)
    auth = make_backbone("flux2", state_dim=None, rope_slots="edit_reference")
    auth.load_state_dict(seq.state_dict())
    v1 = seq(lat, txt, mask, torch.full((1,), 0.5)).velocity
    v2 = auth(lat, txt, mask, torch.full((1,), 0.5)).velocity
    assert not torch.allclose(v1, v2)
    with pytest.raises(ValueError, match="rope_slots"):
        make_backbone("flux2", rope_slots="nope")
