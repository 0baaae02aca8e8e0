"""Issue 24 item 5: a pretrained backbone loads only its kept blocks, in the dtype asked for, with exactly the
tensors of diffusers' full load + pruning (FLUX.2 and Z-Image, sharded and single-file checkpoints)."""
import pytest
import torch
from diffusers import Flux2Transformer2DModel, ZImageTransformer2DModel

from nowwam.modules.backbones import Flux2Backbone, ZImageBackbone
from nowwam.modules.backbones import pruned_load
from nowwam.modules.backbones.flux2 import TINY_FLUX2_CONFIG
from nowwam.modules.backbones.zimage import TINY_ZIMAGE_CONFIG
from nowwam.modules.model import NowWAM

FLUX = {**TINY_FLUX2_CONFIG, "num_layers": 4, "num_single_layers": 6}
ZIMAGE = {**TINY_ZIMAGE_CONFIG, "n_layers": 5}
CASES = {
    "flux2": (Flux2Backbone, Flux2Transformer2DModel, FLUX, {"keep_double": [0, 2, 3], "keep_single": [1, 4, 5]}),
    "zimage": (ZImageBackbone, ZImageTransformer2DModel, ZIMAGE, {"keep_layers": [0, 3, 4]}),
}


def _save(tmp_path, family, shard: bool, dtype=torch.float32):
    _, model_cls, cfg, _ = CASES[family]
    torch.manual_seed(0)
    model = model_cls(**cfg).to(dtype)
    # a small max_shard_size: several shards and an index, as the real checkpoints have
    model.save_pretrained(tmp_path / family, max_shard_size="100KB" if shard else "10GB")
    return tmp_path / family


def _assert_same(a: torch.nn.Module, b: torch.nn.Module):
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for name in sa:
        assert sa[name].dtype == sb[name].dtype and torch.equal(sa[name], sb[name]), name
    assert [p.requires_grad for p in a.parameters()] == [p.requires_grad for p in b.parameters()]


@pytest.mark.parametrize("family", sorted(CASES))
@pytest.mark.parametrize("shard", [True, False])
@pytest.mark.parametrize("dtype", [None, torch.bfloat16])
def test_streamed_pruned_load_is_bit_equal_to_full_load_then_prune(tmp_path, family, shard, dtype):
    backbone_cls, _, _, keep = CASES[family]
    folder = _save(tmp_path, family, shard)
    old = backbone_cls.from_pretrained(folder, subfolder=None, torch_dtype=dtype, low_memory=False, **keep)
    new = backbone_cls.from_pretrained(folder, subfolder=None, torch_dtype=dtype, **keep)
    _assert_same(old.transformer, new.transformer)
    assert next(new.transformer.parameters()).dtype == (dtype or torch.float32)
    assert dict(new.transformer.config) == dict(old.transformer.config)  # the pruned sizes round-trip
    # the streamed parameters live in torch-allocated (64-byte aligned) buffers, not in safetensors' unaligned ones
    assert all(p.data_ptr() % 64 == 0 for p in new.transformer.parameters())
    # the same model, not only the same tensors: one forward gives the same velocity and context. diffusers' own
    # load (the reference) may keep a few tensors in safetensors' unaligned buffers, and CPU kernels can round
    # those differently in the last bit, so the reference's tensors are re-homed first (values unchanged)
    for p in old.transformer.parameters():
        p.data = p.data.clone()
    model_old, model_new = NowWAM(old, chunk_size=4), NowWAM(new, chunk_size=4)
    model_new.load_state_dict(model_old.state_dict())  # the expert is random: share it
    text = old.text_dim
    lat = torch.randn(1, old.transformer.config.in_channels, 2, 4)
    args = (lat, torch.randn(1, 3, text), torch.ones(1, 3, dtype=torch.bool), torch.rand(1), torch.randn(1, 8))
    with torch.no_grad():
        a, b = old(*args), new(*args)
    assert torch.equal(a.velocity, b.velocity)
    assert all(torch.equal(x[0], y[0]) for x, y in zip(a.context, b.context))


@pytest.mark.parametrize("family", sorted(CASES))
def test_a_dropped_block_is_never_read(tmp_path, family, monkeypatch):
    backbone_cls, _, _, keep = CASES[family]
    folder = _save(tmp_path, family, shard=True)
    read = []
    from safetensors import safe_open as real_open

    class Recording:
        def __init__(self, *a, **k):
            self.f = real_open(*a, **k)

        def __enter__(self):
            self.f.__enter__()
            return self

        def __exit__(self, *exc):
            return self.f.__exit__(*exc)

        def keys(self):
            return self.f.keys()

        def get_slice(self, name):
            return self.f.get_slice(name)

        def get_tensor(self, name):
            read.append(name)
            return self.f.get_tensor(name)

    import safetensors

    assert "safe_open" not in vars(pruned_load)  # imported at call time: the patch below is what it opens with
    monkeypatch.setattr(safetensors, "safe_open", Recording)
    backbone_cls.from_pretrained(folder, subfolder=None, **keep)
    dropped = ({"transformer_blocks.1.", "single_transformer_blocks.0.", "single_transformer_blocks.2."}
               if family == "flux2" else {"layers.1.", "layers.2."})
    assert read and not [n for n in read if any(n.startswith(p) for p in dropped)]


def test_a_checkpoint_that_does_not_fit_is_named(tmp_path):
    folder = _save(tmp_path, "flux2", shard=False)
    from safetensors.torch import load_file, save_file

    path = folder / "diffusion_pytorch_model.safetensors"
    weights = load_file(str(path))
    weights["x_embedder.weight"] = torch.zeros(3, 3)
    save_file(weights, str(path))
    with pytest.raises(ValueError, match="x_embedder.weight.*another shape|x_embedder.weight: \\(3, 3\\)"):
        Flux2Backbone.from_pretrained(folder, subfolder=None, keep_double=2)


def test_build_from_config_loads_pruned_in_the_recipes_dtype(tmp_path):
    folder = _save(tmp_path, "flux2", shard=True)
    cfg = {"backbone": "flux2", "pretrained": str(folder), "keep_double": 2, "keep_single": 3, "chunk_size": 4}
    model = NowWAM.from_config(cfg, torch_dtype=torch.bfloat16)
    assert {p.dtype for p in model.parameters()} == {torch.bfloat16}
    assert len(model.backbone.transformer.transformer_blocks) == 2
    assert len(model.backbone.transformer.single_transformer_blocks) == 3
    assert {p.dtype for p in NowWAM.from_config(cfg).parameters()} == {torch.float32}  # the default, unchanged
