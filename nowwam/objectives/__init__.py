"""Training objectives."""
from nowwam.objectives.functional import masked_action_mse, per_sample_mse
from nowwam.objectives.nowwam_loss import NowWAMLoss
from nowwam.objectives.schedules import CoefficientScheduler, linear_schedule

__all__ = ["CoefficientScheduler", "NowWAMLoss", "linear_schedule", "masked_action_mse", "per_sample_mse"]
