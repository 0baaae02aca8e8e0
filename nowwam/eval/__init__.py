"""Evaluation harness: run any TorchRL policy over LIBERO / LIBERO-Plus / RoboCasa GR1 episodes."""
from nowwam.eval.policies import ConstantChunkPolicy, HoldStatePolicy, RandomChunkPolicy
from nowwam.eval.records import EpisodeLog, latest_per_key, read_records
from nowwam.eval.runner import EpisodeRunner, WorkerStartupError, chunked, evaluate
from nowwam.eval.setup import SetupMismatchError, run_setup
from nowwam.eval.shard import IncompleteEvaluationError, merge_shards, parse_shard, shard_tasks
from nowwam.eval.table import CATEGORY_COLUMNS, format_table, save_table, success_table
from nowwam.eval.tasks import EvalTask, episode_seed, libero_tasks, liberoplus_eval_tasks, make_task_env, robocasa_tasks

__all__ = [
    "CATEGORY_COLUMNS",
    "ConstantChunkPolicy",
    "HoldStatePolicy",
    "EpisodeLog",
    "EpisodeRunner",
    "EvalTask",
    "IncompleteEvaluationError",
    "RandomChunkPolicy",
    "SetupMismatchError",
    "WorkerStartupError",
    "chunked",
    "episode_seed",
    "evaluate",
    "format_table",
    "latest_per_key",
    "libero_tasks",
    "liberoplus_eval_tasks",
    "make_task_env",
    "merge_shards",
    "parse_shard",
    "read_records",
    "robocasa_tasks",
    "run_setup",
    "save_table",
    "shard_tasks",
    "success_table",
]
