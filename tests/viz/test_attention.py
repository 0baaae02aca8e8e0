"""Attention maps: probability maps over image tokens, exact recomputation, actions unchanged."""
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from nowwam.modules import NowWAM
from nowwam.modules.action_expert import ATTENTION_OBSERVERS
from nowwam.viz import AttentionRecorder, attention_probabilities

sys.path.insert(0, str(Path(__file__).parent))
from tiny_run import SIZE, tiny_policy  # noqa: E402


def _inputs(b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(b, 6, dtype=torch.bool)
    mask[0, 4:] = False  # padded text must get no attention
    return torch.randn(b, 128, 2, 4, generator=g), torch.randn(b, 6, 48, generator=g), mask, torch.randn(b, 8, generator=g)


def test_probabilities_reproduce_sdpa():
    q, k, v = torch.randn(2, 5, 3, 8), torch.randn(2, 9, 3, 8), torch.randn(2, 9, 3, 8)
    mask = torch.rand(2, 1, 1, 9) > 0.3
    mask[..., 0] = True
    probs = attention_probabilities(q, k, mask)
    ref = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2), attn_mask=mask)
    torch.testing.assert_close(probs @ v.transpose(1, 2), ref)
    assert (probs[~mask.expand_as(probs)] == 0).all()


@pytest.mark.parametrize("backbone,head", [("flux2", "regression"), ("flux2", "flow"), ("zimage", "regression")])
def test_maps_are_probability_maps_and_actions_bit_identical(backbone, head):
    model = NowWAM.tiny(backbone, head=head, head_kwargs={"num_steps": 3} if head == "flow" else None).eval()
    lat, txt, mask, state = _inputs()
    if backbone == "zimage":  # 16 channels, patchified 2x2 inside the model: the same 2 x 4 token grid
        lat, txt = torch.randn(2, 16, 4, 8), torch.randn(2, 6, model.backbone.text_dim)
    with torch.no_grad():
        plain = model.act(lat, txt, mask, state, generator=torch.Generator().manual_seed(1))
        with AttentionRecorder(model) as rec:
            recorded = model.act(lat, txt, mask, state, generator=torch.Generator().manual_seed(1))
    assert torch.equal(plain, recorded)
    assert ATTENTION_OBSERVERS == []  # closed recorder leaves the default path untouched
    maps = rec.maps()
    assert maps.grid == (2, 4) and maps.expert.shape == (2, len(model.expert.blocks), 2, 2, 4)
    for grid, mass in ((maps.expert, maps.expert_mass), (maps.backbone, maps.backbone_mass)):
        assert (grid >= 0).all()
        torch.testing.assert_close(grid.sum((-2, -1)), mass)
        assert (mass > 0).all() and (mass < 1).all()  # text/state (and actions) take the rest
    for which in ("expert", "backbone"):
        for sel in (maps.select(which), maps.select(which, layers=[0], head=1)):
            torch.testing.assert_close(sel.sum((-2, -1)), torch.ones(2))
    # the un-normalised mean map keeps the mean mass of the selected layers/heads
    torch.testing.assert_close(maps.select("expert", normalize=False).sum((-2, -1)), maps.expert_mass.mean((1, 2)))
    with pytest.raises(ValueError, match="out of range"):
        maps.select("expert", layers=[7])


def test_backbone_map_matches_the_backbones_own_attention():
    """probs @ V of the recomputed text->image weights equals the backbone's attention output for text queries."""
    model = NowWAM.tiny().eval()
    lat, txt, mask, state = _inputs()
    with torch.no_grad():
        out = model.backbone(lat, txt, mask, torch.zeros(2), state, compute_velocity=False, debug=True)
    n_txt = out.text_length
    for record in out.records:
        probs = attention_probabilities(record.query[:, :n_txt], record.key, out.context_mask[:, None, None, :])
        mixed = (probs @ record.value.transpose(1, 2)).transpose(1, 2)
        torch.testing.assert_close(mixed, record.output[:, :n_txt].float(), atol=1e-5, rtol=1e-4)


def test_expert_map_matches_the_experts_attention_output():
    """The recomputed expert weights times [context ; action] values give the expert's SDPA output."""
    from nowwam.modules import action_expert

    model = NowWAM.tiny().eval()
    lat, txt, mask, state = _inputs()
    seen = []
    original = action_expert.mixed_attention

    def spy(q, k, v, ck, cv, cm):
        out = original(q, k, v, ck, cv, cm)
        seen.append((q, torch.cat([ck, k], 1), torch.cat([cv, v], 1), torch.cat([cm, torch.ones(k.shape[:2], dtype=torch.bool)], 1), out))
        return out

    action_expert.mixed_attention = spy
    try:
        with torch.no_grad(), AttentionRecorder(model) as rec:
            model.act(lat, txt, mask, state)
    finally:
        action_expert.mixed_attention = original
    for q, k, v, m, out in seen:
        probs = attention_probabilities(q, k, m[:, None, None, :])
        torch.testing.assert_close((probs @ v.transpose(1, 2)).transpose(1, 2), out)
    n_txt = 6 + 1
    first = attention_probabilities(seen[0][0], seen[0][1], seen[0][3][:, None, None, :]).mean(2)
    torch.testing.assert_close(rec.maps().expert[:, 0].flatten(-2), first[..., n_txt : n_txt + 8])


def test_policy_chain_bit_identical_with_maps_on():
    policy, model = tiny_policy()
    image = torch.randint(0, 255, (3, SIZE, SIZE), dtype=torch.uint8)
    td = TensorDict({"observation": {"image": image, "wrist_image": image.flip(-1), "state": torch.randn(8)},
                     "language_instruction": "pick up the bowl"}, [])
    actor = policy.module[-1]
    actor.generator.manual_seed(3)
    plain = policy(td.clone())["vla_action", "chunk"]
    actor.generator.manual_seed(3)
    with AttentionRecorder(model):
        on = policy(td.clone())["vla_action", "chunk"]
    assert torch.equal(plain, on)
    actor.generator.manual_seed(4)  # and the comparison is sensitive: other noise, other chunk
    assert not torch.equal(plain, policy(td.clone())["vla_action", "chunk"])


def test_recorder_without_a_pass_says_so():
    with AttentionRecorder(NowWAM.tiny()) as rec:
        pass
    with pytest.raises(RuntimeError, match="no NowWAM backbone"):
        rec.maps()


def test_token_map_lands_on_its_pixels():
    from nowwam.viz import overlay_map, upsample_map

    grid = torch.zeros(2, 4)
    grid[0, 3] = 1.0  # top-right token = top half of the wrist camera's right edge
    heat = upsample_map(grid, (32, 64))
    row, col = divmod(int(heat.argmax()), 64)
    assert row < 16 and col >= 48
    with pytest.raises(ValueError, match="does not tile"):
        upsample_map(grid, (30, 64))
    out = overlay_map(torch.zeros(3, 32, 64, dtype=torch.uint8), grid)
    assert out[:, :16, 48:].float().mean() > out[:, 16:, :16].float().mean()
