"""Looking inside a policy: attention maps, evaluation and training plots, a run report.

``python -m nowwam.viz {plots,training,report}`` draws them from existing run folders.
"""
from nowwam.viz.attention import AttentionMaps, AttentionRecorder, attention_probabilities
from nowwam.viz.eval_plots import load_records, save_eval_plots, save_report
from nowwam.viz.overlay import overlay_map, save_attention_strip, save_attention_video, upsample_map
from nowwam.viz.report import write_report
from nowwam.viz.rollout import AttentionRolloutRecorder, EpisodeAttention
from nowwam.viz.train_plots import plot_training

__all__ = [
    "AttentionMaps",
    "AttentionRecorder",
    "AttentionRolloutRecorder",
    "EpisodeAttention",
    "attention_probabilities",
    "load_records",
    "overlay_map",
    "plot_training",
    "save_attention_strip",
    "save_attention_video",
    "save_eval_plots",
    "save_report",
    "upsample_map",
    "write_report",
]
