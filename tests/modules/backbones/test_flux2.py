"""FLUX.2-specific backbone checks: stock parity, pruning, loading, masks."""
import copy

import pytest
import torch
from diffusers import Flux2Transformer2DModel
from diffusers.models.transformers.transformer_flux2 import Flux2AttnProcessor, Flux2ParallelSelfAttnProcessor

from nowwam.modules.backbones import Flux2Backbone, KVRecorder, insert_state_token, prune_flux2
from nowwam.modules.backbones.flux2 import TINY_FLUX2_CONFIG


def _stock_copy(bb: Flux2Backbone) -> Flux2Transformer2DModel:
    stock = copy.deepcopy(bb.transformer)
    procs = {}
    for name in stock.attn_processors:
        procs[name] = Flux2AttnProcessor() if name.startswith("transformer_blocks") else Flux2ParallelSelfAttnProcessor()
    stock.set_attn_processor(procs)
    return stock


def _inputs(b=2, n_txt=5, h=2, w=4):
    mask = torch.ones(b, n_txt, dtype=torch.bool)
    mask[0, 3:] = False
    return dict(
        hidden_states=torch.randn(b, h * w, 128),
        encoder_hidden_states=torch.randn(b, n_txt, 48),
        timestep=torch.rand(b),
        img_ids=Flux2Backbone.image_ids(h, w),
        txt_ids=Flux2Backbone.text_ids(n_txt),
    ), mask


@pytest.mark.parametrize("with_mask", [False, True])
def test_recording_is_bit_exact_with_stock_model(with_mask):
    bb = Flux2Backbone.tiny()
    stock = _stock_copy(bb)
    assert all(type(p).__name__.startswith("Recording") for p in bb.transformer.attn_processors.values())
    kw, mask = _inputs()
    attn_mask = mask_full = None
    if with_mask:
        mask_full = torch.cat([mask, torch.ones(2, 8, dtype=torch.bool)], 1)[:, None, None, :]
        attn_mask = {"attention_mask": mask_full}
    rec = KVRecorder()
    ours = bb.transformer(**kw, joint_attention_kwargs={**(attn_mask or {}), "kv_recorder": rec}, return_dict=False)[0]
    ref = stock(**kw, joint_attention_kwargs=attn_mask, return_dict=False)[0]
    assert torch.equal(ours, ref)
    layers = rec.layers()
    assert len(layers) == bb.num_layers == 4
    assert layers[0].key.shape == (2, 13, 2, 16)


def test_wrapper_forward_matches_stock_call():
    bb = Flux2Backbone.tiny(state_dim=None)
    stock = _stock_copy(bb)
    lat = torch.randn(2, 128, 2, 4)
    txt = torch.randn(2, 5, 48)
    mask = torch.ones(2, 5, dtype=torch.bool)
    sigma = torch.rand(2)
    out = bb(lat, txt, mask, sigma)
    ref = stock(
        hidden_states=lat.flatten(2).transpose(1, 2),
        encoder_hidden_states=txt,
        timestep=sigma,
        img_ids=Flux2Backbone.image_ids(2, 4),
        txt_ids=Flux2Backbone.text_ids(5),
        return_dict=False,
    )[0]
    assert torch.equal(out.velocity, ref.transpose(1, 2).reshape(2, 128, 2, 4))


def test_pruning_keeps_selected_blocks_and_weights():
    model = Flux2Transformer2DModel(**{**TINY_FLUX2_CONFIG, "num_layers": 3, "num_single_layers": 4})
    kept_single = model.single_transformer_blocks[2]
    prune_flux2(model, keep_double=2, keep_single=[0, 2])
    assert len(model.transformer_blocks) == 2 and len(model.single_transformer_blocks) == 2
    assert model.single_transformer_blocks[1] is kept_single
    assert model.config.num_layers == 2 and model.config.num_single_layers == 2
    bb = Flux2Backbone(model)
    assert bb.num_layers == 4
    with pytest.raises(ValueError, match="keep_double"):
        prune_flux2(model, keep_double=[0, 5])
    with pytest.raises(ValueError, match="keep_single"):
        prune_flux2(model, keep_single=[])


@pytest.mark.parametrize("layout", ["bare", "pipeline"])
def test_save_pretrained_round_trip(tmp_path, layout):
    full = Flux2Transformer2DModel(**{**TINY_FLUX2_CONFIG, "num_layers": 3, "num_single_layers": 3})
    root = tmp_path / "model"
    full.save_pretrained(root if layout == "bare" else root / "transformer")
    loaded = Flux2Backbone.from_pretrained(root, keep_double=2, keep_single=[1, 2], state_dim=None)
    assert loaded.num_layers == 4
    ref = Flux2Backbone(prune_flux2(copy.deepcopy(full), 2, [1, 2]), state_dim=None)
    lat, txt, mask = torch.randn(1, 128, 2, 4), torch.randn(1, 4, 48), torch.ones(1, 4, dtype=torch.bool)
    sigma = torch.tensor([0.3])
    torch.testing.assert_close(loaded(lat, txt, mask, sigma).velocity, ref(lat, txt, mask, sigma).velocity,
                               rtol=1e-5, atol=1e-6)
    # the pruned model saves and reloads as a pruned model
    loaded.save_pretrained(tmp_path / "pruned")
    again = Flux2Backbone.from_pretrained(tmp_path / "pruned", state_dim=None)
    assert again.num_layers == 4
    # same weights (checked exactly), same config; the forward may differ in the last bits, as reloaded tensors can
    # sit at other alignments and take other SIMD paths (seen: 2.4e-7 with safetensors 0.8)
    for key, value in ref.state_dict().items():
        assert torch.equal(again.state_dict()[key], value), key
    torch.testing.assert_close(again(lat, txt, mask, sigma).velocity, ref(lat, txt, mask, sigma).velocity,
                               rtol=1e-5, atol=1e-6)


def test_state_token_is_inserted_after_valid_text():
    text = torch.arange(8.0).reshape(2, 4, 1)
    mask = torch.tensor([[True, False, False, False], [True, True, True, True]])
    out, m = insert_state_token(text, mask, torch.tensor([[-1.0], [-2.0]]))
    assert out[0, :, 0].tolist() == [0.0, -1.0, 1.0, 2.0, 3.0]
    assert out[1, :, 0].tolist() == [4.0, 5.0, 6.0, 7.0, -2.0]
    assert m.tolist() == [[True, True, False, False, False], [True] * 5]


def test_two_stream_context_ignores_target():
    bb = Flux2Backbone.tiny()
    lat, txt = torch.randn(2, 128, 2, 4), torch.randn(2, 5, 48)
    mask, state, sigma = torch.ones(2, 5, dtype=torch.bool), torch.randn(2, 8), torch.rand(2)
    a = bb(lat, txt, mask, sigma, state, target_latent=torch.randn(2, 128, 2, 4))
    b = bb(lat, txt, mask, sigma, state, target_latent=torch.randn(2, 128, 2, 4))
    assert a.context_mask.shape == (2, 6 + 8)
    for (ka, va), (kb, vb) in zip(a.context, b.context):
        torch.testing.assert_close(ka, kb)
        torch.testing.assert_close(va, vb)
    assert not torch.allclose(a.velocity, b.velocity)


def test_clear_errors():
    bb = Flux2Backbone.tiny()
    lat, txt, mask = torch.randn(2, 128, 2, 4), torch.randn(2, 5, 48), torch.ones(2, 5, dtype=torch.bool)
    sig, st = torch.rand(2), torch.randn(2, 8)
    with pytest.raises(ValueError, match="channels"):
        bb(torch.randn(2, 64, 2, 4), txt, mask, sig, st)
    with pytest.raises(ValueError, match="text_embeds"):
        bb(lat, torch.randn(2, 5, 47), mask, sig, st)
    with pytest.raises(TypeError, match="bool"):
        bb(lat, txt, mask.long(), sig, st)
    with pytest.raises(ValueError, match="sigma"):
        bb(lat, txt, mask, torch.rand(3), st)
    with pytest.raises(ValueError, match="state"):
        bb(lat, txt, mask, sig, None)
    nan = lat.clone()
    nan[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        bb(nan, txt, mask, sig, st)
    with pytest.raises(TypeError, match="Flux2Transformer2DModel"):
        Flux2Backbone(torch.nn.Linear(2, 2))


def test_gradient_checkpointing_keeps_outputs_and_gradients():
    from nowwam.modules import NowWAM
    from nowwam.objectives import NowWAMLoss
    from tests.conftest import make_batch

    torch.manual_seed(0)
    model = NowWAM.tiny(chunk_size=4)
    for p in model.expert.parameters():  # open the adaLN gates so the action loss reaches the backbone
        torch.nn.init.normal_(p, std=0.1)
    td = make_batch(model)

    def grads(m):
        m.zero_grad()
        out = NowWAMLoss(m, generator=torch.Generator().manual_seed(1))(td.clone())
        (out["loss_action"] + out["loss_denoise"]).backward()
        return [p.grad.clone() for p in m.backbone.parameters() if p.grad is not None], out

    ref, out_ref = grads(model)
    ckpt = copy.deepcopy(model)
    ckpt.backbone.transformer.enable_gradient_checkpointing()
    got, out_ckpt = grads(ckpt)
    torch.testing.assert_close(out_ckpt["loss_action"], out_ref["loss_action"])
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)
