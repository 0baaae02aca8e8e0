"""Mixture-of-transformers attention: the two-pass computation is one joint masked attention."""
import pytest
import torch
import torch.nn.functional as F

from nowwam.modules import ActionExpert, ActionExpertConfig, NowWAM, mixed_attention
from tests.conftest import make_batch


def joint_reference(q_ctx, k_ctx, v_ctx, ctx_mask, q_act, k_act, v_act):
    """One attention over [context | actions] with NowWAM's mask, built from scratch."""
    n_ctx, n_act = q_ctx.shape[1], q_act.shape[1]
    q = torch.cat([q_ctx, q_act], 1).transpose(1, 2)
    k = torch.cat([k_ctx, k_act], 1).transpose(1, 2)
    v = torch.cat([v_ctx, v_act], 1).transpose(1, 2)
    n = n_ctx + n_act
    is_act = torch.arange(n) >= n_ctx
    # context rows see context only; action rows see everything; padded text keys are never seen
    allowed = (is_act[:, None] | ~is_act[None, :]).expand(q.shape[0], n, n).clone()
    allowed[:, :, :n_ctx] &= ctx_mask[:, None, :]
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed[:, None]).transpose(1, 2)
    return out[:, :n_ctx], out[:, n_ctx:]


def test_two_pass_equals_joint_masked_attention(backbone_name):
    model = NowWAM.tiny(backbone_name, chunk_size=4).eval()
    # non-zero adaLN so attention actually matters
    for p in model.expert.parameters():
        torch.nn.init.normal_(p, std=0.2)
    td = make_batch(model)
    obs = td["observation"]
    ctx = model.backbone(obs["latent"], obs["text_embeds"], obs["text_mask"], torch.rand(3), obs["state"], debug=True)
    captured = []
    hooks = [
        blk.register_forward_hook(lambda m, args, out: captured.append((m, args)))
        for blk in model.expert.blocks
    ]
    predict = model._predictor(ctx)
    predict(torch.randn(3, 4, 7), torch.rand(3))
    for h in hooks:
        h.remove()
    assert len(captured) == model.backbone.num_layers == len(ctx.records)
    n_ctx = ctx.context_mask.shape[1]
    valid = ctx.context_mask
    for (block, (x, temb, k_ctx, v_ctx, mask, rope)), rec in zip(captured, ctx.records):
        shift, scale = block.modulation(F.silu(temb))[:, None].chunk(6, dim=-1)[:2]
        q, k, v = block.qkv(x, shift, scale, rope)
        ctx_rows, act_rows = joint_reference(rec.query[:, :n_ctx], k_ctx, v_ctx, mask, q, k, v)
        torch.testing.assert_close(act_rows, mixed_attention(q, k, v, k_ctx, v_ctx, mask), atol=1e-5, rtol=1e-5)
        # the backbone's own attention (stock processors) is the context rows of the joint attention
        torch.testing.assert_close(ctx_rows[valid], rec.output[:, :n_ctx][valid], atol=1e-5, rtol=1e-5)


def test_padded_text_content_changes_nothing(backbone_name):
    model = NowWAM.tiny(backbone_name, chunk_size=4).eval()
    for p in model.expert.parameters():
        torch.nn.init.normal_(p, std=0.2)
    td = make_batch(model)
    obs = td["observation"]
    noisy_pad = obs["text_embeds"] + 5.0 * torch.randn_like(obs["text_embeds"]) * ~obs["text_mask"][..., None]
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    a = model.act(obs["latent"], obs["text_embeds"], obs["text_mask"], obs["state"], generator=g())
    b = model.act(obs["latent"], noisy_pad, obs["text_mask"], obs["state"], generator=g())
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    sig = torch.full((3,), 0.4)
    va = model.backbone(obs["latent"], obs["text_embeds"], obs["text_mask"], sig, obs["state"]).velocity
    vb = model.backbone(obs["latent"], noisy_pad, obs["text_mask"], sig, obs["state"]).velocity
    torch.testing.assert_close(va, vb, atol=1e-5, rtol=1e-5)
    # ...while a real text token does matter
    changed = obs["text_embeds"].clone()
    changed[:, 0] += 1.0
    c = model.act(obs["latent"], changed, obs["text_mask"], obs["state"], generator=g())
    assert not torch.allclose(a, c, atol=1e-4)


def test_expert_shape_errors():
    cfg = ActionExpertConfig(num_layers=2, num_heads=2, head_dim=8, width=16, action_dim=3, chunk_size=4)
    expert = ActionExpert(cfg)
    ctx = [(torch.randn(1, 5, 2, 8), torch.randn(1, 5, 2, 8))]
    with pytest.raises(ValueError, match="depth-matched"):
        expert(torch.randn(1, 4, 3), torch.rand(1), ctx, torch.ones(1, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="action_dim"):
        expert(torch.randn(1, 4, 5), torch.rand(1), ctx * 2, torch.ones(1, 5, dtype=torch.bool))


def test_expert_is_depth_and_head_matched(backbone_name):
    model = NowWAM.tiny(backbone_name)
    bb = model.backbone
    cfg = model.expert.cfg
    assert (cfg.num_layers, cfg.num_heads, cfg.head_dim) == (bb.num_layers, bb.num_heads, bb.head_dim)
