"""The authors' RoboCasa preset: their public RoboCasa config (github.com/xmz111/NowWAM), not LIBERO's details."""
import pytest

from nowwam.training.config import PRESETS, ConfigError, ExperimentConfig, apply_overrides
from nowwam.training.builders import build_model


def test_robocasa_authors_preset():
    cfg = PRESETS["robocasa_authors"]()
    m = cfg.model
    assert (m.keep_double, m.keep_single) == (5, 20)  # single blocks not pruned
    assert (m.head, m.flow_steps, m.flow_shift, m.flow_loss_weighting) == ("flow", 4, 5.0, "bell")
    assert (m.action_dim, m.state_dim, m.chunk_size) == (47, 76, 16)
    assert cfg.data.normalizer == "zscore_clamped" and cfg.data.state_norm_dims == [0, 1, 2, 9, 10, 11]
    assert cfg.data.image_size == 224 and cfg.eval.chunk_execute == 16
    libero = PRESETS["libero_authors"]()
    assert (libero.model.keep_single, libero.eval.chunk_execute, libero.data.normalizer) == (10, 12, "minmax_clamped")


def test_new_fields_are_checked():
    cfg = ExperimentConfig()
    with pytest.raises(ConfigError, match="flow_loss_weighting"):
        apply_overrides(cfg, ["model.flow_loss_weighting=cosine"])
    with pytest.raises(ConfigError, match="state_norm_dims"):
        apply_overrides(cfg, ["data.state_norm_dims=[0,0]"])
    assert apply_overrides(cfg, ["data.state_norm_dims=[9,0]", "data.normalizer=zscore"]).data.state_norm_dims == [0, 9]


def test_the_env_layout_variant_builds_a_weighted_flow_model():
    cfg = apply_overrides(ExperimentConfig(), ["model.head=flow", "model.flow_loss_weighting=bell", "model.action_dim=29",
                                               "model.state_dim=29"])
    model = build_model(cfg.model, text_dim=16)
    assert model.head.loss_weighting == "bell" and model.action_dim == 29


def test_robocasa_zscore_is_clipped_at_five():
    # github xmz111/NowWAM training/robocasa_data.py normalize(): (x - mean) / (std + 1e-8), then clip to [-5, 5]
    from types import SimpleNamespace

    import torch

    from nowwam.data.normalize import NORMALIZER_RULES, NORMALIZER_STATISTIC, MinMaxNormalize
    from nowwam.keys import STATE_KEY

    rule = PRESETS["robocasa_authors"]().data.normalizer
    x = torch.randn(400, 3)
    stats = {"observation.state": {"min": x.min(0).values.tolist(), "max": x.max(0).values.tolist(),
                                   "mean": x.mean(0).tolist(), "std": x.std(0, unbiased=False).tolist()}}
    norm = MinMaxNormalize.from_dataset(SimpleNamespace(stats=stats), {STATE_KEY: STATE_KEY},
                                        statistic=NORMALIZER_STATISTIC[rule], **NORMALIZER_RULES[rule])
    far = x.mean(0) + 20 * x.std(0, unbiased=False)
    assert torch.allclose(norm.normalize(STATE_KEY, far[None]), torch.full((1, 3), 5.0))
    near = x.mean(0) + 2 * x.std(0, unbiased=False)
    assert torch.allclose(norm.normalize(STATE_KEY, near[None]), torch.full((1, 3), 2.0), atol=1e-4)
