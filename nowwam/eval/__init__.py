"""Evaluation harness: run any TorchRL policy over LIBERO / LIBERO-Plus episodes."""
from nowwam.eval.policies import ConstantChunkPolicy, RandomChunkPolicy
from nowwam.eval.records import EpisodeLog, read_records
from nowwam.eval.runner import EpisodeRunner, chunked, evaluate
from nowwam.eval.table import CATEGORY_COLUMNS, format_table, save_table, success_table
from nowwam.eval.tasks import EvalTask, libero_tasks, make_task_env

__all__ = [
    "CATEGORY_COLUMNS",
    "ConstantChunkPolicy",
    "EpisodeLog",
    "EpisodeRunner",
    "EvalTask",
    "RandomChunkPolicy",
    "chunked",
    "evaluate",
    "format_table",
    "libero_tasks",
    "make_task_env",
    "read_records",
    "save_table",
    "success_table",
]
