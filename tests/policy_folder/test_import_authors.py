"""Importing a checkpoint in the authors' released format (github xmz111/NowWAM: nowwam/policy.py reads it,
training/export.py writes it): model.pth {"mot", "proprio_encoder"}, dataset_stats.json, config.json.

The tiny checkpoint below is written from their model code's names and shapes (klein.py: the FLUX.2 reference
transformer under mixtures.video.transformer, its blocks registered twice; ActionDiTFlux2 under mixtures.action),
and the reference forward of their action expert is written from that code, not from ours.
"""
from __future__ import annotations

import json
import math

import pytest
import torch
import torch.nn.functional as F

from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY
from nowwam.modules import make_backbone
from nowwam.policy_folder import EncoderSpec, NowWAMPolicy
from nowwam.policy_folder.import_authors import import_authors, read_authors_checkpoint

H, HEADS, HD, CTX, CH, MLP = 32, 2, 16, 48, 128, 64  # tiny video transformer (mlp_ratio 2)
W, A, P, TC = 16, 7, 8, 32  # expert width, action dim, proprio dim, time channels
ND, NS = 2, 2
SPEC = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3))


def _their_state(seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g) * 0.2  # noqa: E731
    v = {"img_in.weight": r(H, CH), "txt_in.weight": r(H, CTX), "time_in.in_layer.weight": r(H, TC),
         "time_in.out_layer.weight": r(H, H), "double_stream_modulation_img.lin.weight": r(6 * H, H),
         "double_stream_modulation_txt.lin.weight": r(6 * H, H), "single_stream_modulation.lin.weight": r(3 * H, H),
         "final_layer.linear.weight": r(CH, H), "final_layer.adaLN_modulation.1.weight": r(2 * H, H)}
    for i in range(ND):
        for s in ("img", "txt"):
            v.update({f"double_blocks.{i}.{s}_attn.qkv.weight": r(3 * H, H),
                      f"double_blocks.{i}.{s}_attn.norm.query_norm.scale": 1 + r(HD),
                      f"double_blocks.{i}.{s}_attn.norm.key_norm.scale": 1 + r(HD),
                      f"double_blocks.{i}.{s}_attn.proj.weight": r(H, H),
                      f"double_blocks.{i}.{s}_mlp.0.weight": r(2 * MLP, H), f"double_blocks.{i}.{s}_mlp.2.weight": r(H, MLP)})
    for i in range(NS):
        v.update({f"single_blocks.{i}.linear1.weight": r(3 * H + 2 * MLP, H), f"single_blocks.{i}.linear2.weight": r(H, H + MLP),
                  f"single_blocks.{i}.norm.query_norm.scale": 1 + r(HD), f"single_blocks.{i}.norm.key_norm.scale": 1 + r(HD)})
    mot = {f"mixtures.video.transformer.{k}": t for k, t in v.items()}
    mot.update({f"mixtures.video.{k}": t.clone() for k, t in v.items() if k.startswith(("double_blocks", "single_blocks"))})
    inner, m = HEADS * HD, 4 * W
    a = {"action_encoder.weight": r(W, A), "action_encoder.bias": r(W), "time_in.in_layer.weight": r(W, TC),
         "time_in.out_layer.weight": r(W, W), "double_stream_modulation_img.lin.weight": r(6 * W, W),
         "single_stream_modulation.lin.weight": r(3 * W, W), "head.linear.weight": r(A, W),
         "head.adaLN_modulation.1.weight": r(2 * W, W)}
    for i in range(ND):
        a.update({f"double_blocks.{i}.img_attn.qkv.weight": r(3 * inner, W),
                  f"double_blocks.{i}.img_attn.norm.query_norm.scale": 1 + r(HD),
                  f"double_blocks.{i}.img_attn.norm.key_norm.scale": 1 + r(HD),
                  f"double_blocks.{i}.img_attn.proj.weight": r(W, inner),
                  f"double_blocks.{i}.img_mlp.0.weight": r(2 * m, W), f"double_blocks.{i}.img_mlp.2.weight": r(W, m)})
    for i in range(NS):
        a.update({f"single_blocks.{i}.linear1.weight": r(3 * inner + 2 * m, W),
                  f"single_blocks.{i}.linear2.weight": r(W, inner + m),
                  f"single_blocks.{i}.norm.query_norm.scale": 1 + r(HD), f"single_blocks.{i}.norm.key_norm.scale": 1 + r(HD)})
    mot.update({f"mixtures.action.{k}": t for k, t in a.items()})
    return {"mot": mot, "proprio_encoder": {"weight": r(CTX, P), "bias": r(CTX)}}


CONFIG = {"backbone": "klein", "double_blocks": ND, "single_blocks": NS, "action_dim": A, "proprio_dim": P,
          "action_hidden_dim": W, "action_regression": True, "num_inference_steps": 1, "action_horizon": 16,
          "replan_steps": 12, "qwen_hidden_layers": [1, 2, 3], "format": "nowwam_torch_state_dict"}
STATS = {"state": {"default": {"global_min": [-1.0] * P, "global_max": [2.0] * (P - 1) + [-1.0]}},
         "action": {"default": {"global_min": [-0.5] * A, "global_max": [0.5] * A}}}


def _write(folder, state, config=CONFIG, stats=STATS):
    folder.mkdir(parents=True, exist_ok=True)
    torch.save(state, folder / "model.pth")
    (folder / "config.json").write_text(json.dumps(config))
    (folder / "dataset_stats.json").write_text(json.dumps(stats))
    return folder


def _arch():
    return {k: v for k, v in dict(make_backbone("flux2").transformer.config).items() if not k.startswith("_")}


# -- their action expert's forward, from their code (ActionDiTFlux2 pre_dit / blocks / Flux2ActionHead) -------------
def _rms(x, scale):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + 1e-6) * scale


def _ln(x):
    return F.layer_norm(x, (x.shape[-1],), eps=1e-6)


def _timestep_embedding(t, dim, max_period=10000, time_factor=1000.0):
    t = time_factor * t
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
    args = t[:, None].float() * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def _their_action_forward(a, actions, t, context, mask):
    lin = lambda x, k: x @ a[k].T  # noqa: E731
    x = actions @ a["action_encoder.weight"].T + a["action_encoder.bias"]
    e = _timestep_embedding(t, TC)
    vec = lin(F.silu(lin(e, "time_in.in_layer.weight")), "time_in.out_layer.weight")
    d = lin(F.silu(vec), "double_stream_modulation_img.lin.weight")[:, None].chunk(6, -1)
    s = lin(F.silu(vec), "single_stream_modulation.lin.weight")[:, None].chunk(3, -1)

    def attend(qkv, prefix, ck, cv):
        q, k, v = (z.unflatten(-1, (HEADS, HD)) for z in qkv.chunk(3, -1))
        q, k = _rms(q, a[f"{prefix}query_norm.scale"]), _rms(k, a[f"{prefix}key_norm.scale"])
        keys, vals = torch.cat([ck, k], 1), torch.cat([cv, v], 1)
        m = torch.cat([mask, torch.ones(mask.shape[0], k.shape[1], dtype=torch.bool)], 1)
        logits = torch.einsum("bqhd,bkhd->bhqk", q, keys) / math.sqrt(HD)
        w = logits.masked_fill(~m[:, None, None], float("-inf")).softmax(-1)
        return torch.einsum("bhqk,bkhd->bqhd", w, vals).flatten(2)

    for i in range(ND):
        p = f"double_blocks.{i}."
        shift1, scale1, gate1, shift2, scale2, gate2 = d
        h = (1 + scale1) * _ln(x) + shift1
        x = x + gate1 * lin(attend(lin(h, p + "img_attn.qkv.weight"), p + "img_attn.norm.", *context[i]), p + "img_attn.proj.weight")
        g, u = lin((1 + scale2) * _ln(x) + shift2, p + "img_mlp.0.weight").chunk(2, -1)
        x = x + gate2 * lin(F.silu(g) * u, p + "img_mlp.2.weight")
    inner = HEADS * HD
    for i in range(NS):
        p = f"single_blocks.{i}."
        shift, scale, gate = s
        qkv, mlp = lin((1 + scale) * _ln(x) + shift, p + "linear1.weight").split([3 * inner, 8 * W], -1)
        att = attend(qkv, p + "norm.", *context[ND + i])
        g, u = mlp.chunk(2, -1)
        x = x + gate * lin(torch.cat([att, F.silu(g) * u], -1), p + "linear2.weight")
    shift, scale = lin(F.silu(vec), "head.adaLN_modulation.1.weight").chunk(2, -1)  # their order: (shift, scale)
    return lin((1 + scale[:, None]) * _ln(x) + shift[:, None], "head.linear.weight")


def test_imported_policy_reproduces_their_action_expert_and_loads_as_a_policy_folder(tmp_path):
    state = _their_state()
    src = _write(tmp_path / "theirs", state)
    policy = import_authors(src, tmp_path / "ours", encoders=SPEC, backbone_config=_arch())
    again = NowWAMPolicy.from_pretrained(tmp_path / "ours")
    model = again.actor.model
    assert again.recipe["model.expert_style"] == "mirrored" and again.gripper["convention"] == "unit"
    a = {k.removeprefix("mixtures.action."): v for k, v in state["mot"].items() if k.startswith("mixtures.action.")}
    g = torch.Generator().manual_seed(3)
    actions, t = torch.randn(2, 16, A, generator=g), torch.tensor([1.0, 0.3])
    context = [(torch.randn(2, 5, HEADS, HD, generator=g), torch.randn(2, 5, HEADS, HD, generator=g)) for _ in range(ND + NS)]
    mask = torch.tensor([[1, 1, 1, 0, 0], [1] * 5]).bool()
    with torch.no_grad():
        ours = model.expert(actions, t, context, mask)
        theirs = _their_action_forward(a, actions, t, context, mask)
    assert torch.allclose(ours, theirs, atol=1e-5), (ours - theirs).abs().max()
    # the video transformer: fused qkv split, (shift, scale) -> (scale, shift), proprio -> the state token
    tr, mot = model.backbone.transformer, state["mot"]
    q, k, v = mot["mixtures.video.transformer.double_blocks.1.txt_attn.qkv.weight"].chunk(3)
    assert torch.equal(tr.transformer_blocks[1].attn.add_k_proj.weight, k)
    shift, scale = mot["mixtures.video.transformer.final_layer.adaLN_modulation.1.weight"].chunk(2)
    assert torch.equal(tr.norm_out.linear.weight, torch.cat([scale, shift]))
    assert torch.equal(model.backbone.state_proj.weight, state["proprio_encoder"]["weight"])
    assert torch.equal(policy.actor.model.expert.action_in.bias, a["action_encoder.bias"])
    # the normaliser: their LIBERO min-max, a constant dim kept as x - min, clamped to [-5, 5]
    norm = again.actor.normalizer
    x = torch.tensor([[0.5] * (P - 1) + [-0.25]])
    assert torch.allclose(norm.normalize(STATE_KEY, x), torch.tensor([[0.0] * (P - 1) + [0.75]]), atol=1e-6)
    assert torch.allclose(norm.normalize(ACTION_CHUNK_KEY, torch.full((1, A), 0.25)), torch.full((1, A), 0.5))
    # and the whole folder acts: observations in, a chunk out
    from tensordict import TensorDict

    from nowwam.keys import IMAGE_KEY, WRIST_IMAGE_KEY

    obs = TensorDict({IMAGE_KEY: torch.randint(0, 256, (1, 3, 40, 40), dtype=torch.uint8),
                      WRIST_IMAGE_KEY: torch.randint(0, 256, (1, 3, 40, 40), dtype=torch.uint8),
                      STATE_KEY: torch.rand(1, P), "language_instruction": ["pick up the bowl"]}, [1])
    assert again(obs)[ACTION_CHUNK_KEY].shape == (1, 16, A)


def test_robocasa_stats_become_a_clipped_zscore_on_their_dims(tmp_path):
    stats = {"proprio": {"mean": [1.0] * P, "std": [2.0] * P}, "actions": {"mean": [0.0] * A, "std": [0.5] * A}}
    src = _write(tmp_path / "theirs", _their_state(), stats=stats)
    norm = import_authors(src, tmp_path / "ours", encoders=SPEC, backbone_config=_arch()).actor.normalizer
    y = norm.normalize(STATE_KEY, torch.full((1, P), 5.0))
    assert torch.allclose(y[0, :3], torch.full((3,), 2.0)) and torch.allclose(y[0, 3:6], torch.full((3,), 5.0))
    assert torch.allclose(norm.normalize(ACTION_CHUNK_KEY, torch.full((1, A), 10.0)), torch.full((1, A), 5.0))


def test_anything_but_their_plain_state_dict_is_refused_by_name(tmp_path):
    import argparse

    bad = _write(tmp_path / "pickled", {"mot": {"x": argparse.Namespace(a=1)}, "proprio_encoder": {}})
    with pytest.raises(ValueError, match="model.pth.*weights_only"):
        read_authors_checkpoint(bad)
    extra = _write(tmp_path / "extra", {"mot": {}, "proprio_encoder": {}, "optimizer": {}})
    with pytest.raises(ValueError, match="model.pth: expected exactly the groups"):
        read_authors_checkpoint(extra)
    state = _their_state()
    del state["mot"]["mixtures.action.head.linear.weight"]
    with pytest.raises(KeyError, match="head.linear.weight"):
        import_authors(_write(tmp_path / "short", state), tmp_path / "o", encoders=SPEC, backbone_config=_arch())
    state = _their_state()
    state["mot"]["mixtures.video.double_blocks.0.img_attn.proj.weight"] += 1
    with pytest.raises(ValueError, match="differs from"):
        import_authors(_write(tmp_path / "alias", state), tmp_path / "o2", encoders=SPEC, backbone_config=_arch())
