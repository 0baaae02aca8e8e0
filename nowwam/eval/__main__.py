"""Command line: ``python -m nowwam.eval --results out/r.jsonl --suites libero_goal ...``.

Runs (or resumes) an evaluation and prints / saves the success table.
``--policy`` takes ``zero``, ``random`` or ``module:factory`` (a zero-argument
callable returning a TensorDict policy); ``--env-fn`` takes ``module:function``.
"""
from __future__ import annotations

import argparse
import importlib
from pathlib import Path

from nowwam.eval.policies import ConstantChunkPolicy, RandomChunkPolicy
from nowwam.eval.runner import evaluate
from nowwam.eval.table import save_table
from nowwam.eval.tasks import libero_tasks, make_task_env

__all__ = ["main"]


def _load(spec: str):
    module, _, name = spec.partition(":")
    if not name:
        raise SystemExit(f"expected module:attribute, got {spec!r}")
    return getattr(importlib.import_module(module), name)


def _policy_fn(spec: str):
    if spec == "zero":
        return ConstantChunkPolicy
    if spec == "random":
        return RandomChunkPolicy
    return _load(spec)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nowwam.eval", description=__doc__)
    parser.add_argument("--results", required=True, help="episode log (.jsonl); resumed if it exists")
    parser.add_argument("--table-dir", default=None, help="where to save the success table (default: next to --results)")
    parser.add_argument("--benchmark", choices=["libero", "liberoplus"], default="libero")
    parser.add_argument("--suites", nargs="+", default=["libero_spatial", "libero_object", "libero_goal", "libero_10"])
    parser.add_argument("--task-ids", nargs="*", type=int, default=None)
    parser.add_argument("--episodes", type=int, default=50, help="LIBERO init states per task")
    parser.add_argument("--categories", nargs="*", default=None, help="LIBERO-Plus categories to keep")
    parser.add_argument("--limit", type=int, default=None, help="LIBERO-Plus: first N tasks after filtering")
    parser.add_argument("--runnable-only", action="store_true", help="LIBERO-Plus: skip tasks whose assets are missing")
    parser.add_argument("--policy", default="zero")
    parser.add_argument("--env-fn", default=None)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--chunk-size", type=int, default=16)
    parser.add_argument("--execute", type=int, default=12)
    parser.add_argument("--max-steps", default="standard", help="standard | authors | an int")
    parser.add_argument("--settle-steps", type=int, default=10)
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--render-size", type=int, default=256)
    parser.add_argument("--no-reflections", action="store_true")
    parser.add_argument("--video-dir", default=None)
    parser.add_argument("--episode-timeout", type=float, default=None)
    parser.add_argument("--retry-errors", action="store_true")
    args = parser.parse_args(argv)

    max_steps = int(args.max_steps) if args.max_steps.isdigit() else args.max_steps
    env_options = {
        "max_steps": max_steps,
        "settle_steps": args.settle_steps,
        "image_size": args.image_size,
        "render_size": args.render_size,
    }
    if args.no_reflections:
        from nowwam.envs.sim_hooks import RenderOptions

        env_options["render"] = RenderOptions(reflections=False)
    if args.benchmark == "libero":
        tasks = libero_tasks(args.suites, task_ids=args.task_ids, episodes=args.episodes)
    else:
        from nowwam.envs.liberoplus import liberoplus_eval_tasks

        tasks = liberoplus_eval_tasks(
            suites=args.suites, categories=args.categories, runnable_only=args.runnable_only, limit=args.limit
        )
    env_fn = _load(args.env_fn) if args.env_fn else make_task_env
    records = evaluate(
        tasks,
        args.results,
        policy_fn=_policy_fn(args.policy),
        env_fn=env_fn,
        env_options=env_options,
        num_workers=args.workers,
        chunk_size=args.chunk_size,
        execute=args.execute,
        video_dir=args.video_dir,
        retry_errors=args.retry_errors,
        episode_timeout=args.episode_timeout,
        verbose=True,
    )
    save_table(records, args.table_dir or Path(args.results).parent)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
