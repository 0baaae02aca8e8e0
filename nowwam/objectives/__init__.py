"""Training objectives."""
from nowwam.objectives.functional import masked_action_mse, per_sample_mse
from nowwam.objectives.nowwam_loss import NowWAMLoss

__all__ = ["NowWAMLoss", "masked_action_mse", "per_sample_mse"]
