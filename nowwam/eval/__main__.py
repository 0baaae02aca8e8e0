"""Command line: ``python -m nowwam.eval --results out/r.jsonl --suites libero_goal ...``.

Runs (or resumes) an evaluation and prints / saves the success table
(``python -m nowwam.viz plots --records ...`` draws its plots).
``--benchmark robocasa [--tasks NAME ...]`` runs the RoboCasa GR1 tabletop
protocol (24 tasks x 50 seeded episodes; needs the RoboCasa interpreter,
``$NOWWAM_ROBOCASA_PYTHON``). ``--policy`` takes ``zero``, ``random``, ``hold`` (repeat the state: RoboCasa's no-op),
``module:factory`` (a zero-argument callable returning a TensorDict policy), a policy folder
(an existing directory written by ``NowWAMPolicy.save_pretrained`` / ``export_policy``) or a hub id
holding one (``org/name`` or ``org/name@revision``, downloaded once, then loaded by every worker from
the local snapshot). A folder's recipe and evaluation setup apply: ``--image-size``, ``--chunk-size``,
the reflections (from its training recipe) and ``--execute``, ``--protocol``, ``--precision``,
``--render-size``, ``--liberoplus-task-string``, ``--liberoplus-rollout`` (from its ``config.json``
``eval`` section) default to what it states; an explicit different value is refused by name (exit 2),
and its gripper convention maps the actions to the simulator's -1 / +1. Each benchmark's suites,
categories, task list and env options come from its object (:mod:`nowwam.eval.benchmarks`).
``--env-fn`` takes ``module:function``.
Every argument is checked before anything runs. ``--shard K/N`` runs one block
of the task list; ``python -m nowwam.eval merge --results out/r.jsonl`` then
checks that the shards cover every episode exactly once and writes the table.

Exit status: 0 all episodes completed; 1 some episodes errored (the table
shows them apart); 2 bad arguments, a changed setup, or an incomplete merge;
3 a worker could not start.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path
from typing import Any

from nowwam.envs.liberoplus import ROLLOUTS, TASK_STRINGS
from nowwam.envs.protocol import EVAL_PROTOCOLS, RENAMED_PROTOCOLS
from nowwam.eval.benchmarks import BENCHMARKS, EvalChoices
from nowwam.eval.cli import (expand_init_states, init_state_ranges, int_at_least, parse_max_steps, positive_float,
                             shard_arg)
from nowwam.eval.policies import ConstantChunkPolicy, HoldStatePolicy, RandomChunkPolicy, policy_folder_factory
from nowwam.eval.runner import WorkerStartupError, check_chunking, evaluate
from nowwam.eval.setup import SetupMismatchError
from nowwam.eval.shard import IncompleteEvaluationError, merge_shards, shard_results_path
from nowwam.eval.table import save_table
from nowwam.eval.tasks import LIBERO_INIT_STATES, make_task_env
from nowwam.folder_lock import FolderBusyError
from nowwam.modules.precision import PRECISIONS
from nowwam.renamed import renamed_value
from nowwam.safe_write import UnsafePathError

__all__ = ["build_parser", "main", "merge_main"]


def _load(spec: str, flag: str):
    module, _, name = spec.partition(":")
    if not name:
        raise SystemExit(f"{flag}: expected module:attribute, got {spec!r}")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as err:
        raise SystemExit(f"{flag} {spec!r}: {type(err).__name__}: {err}") from None


_BUILTIN_POLICIES = {"zero": ConstantChunkPolicy, "random": RandomChunkPolicy, "hold": HoldStatePolicy}
#: the chunking, image size and precision of a policy that states none (the NowWAM paper's 16 / 12, 224 px)
_DEFAULTS = {"chunk_size": 16, "execute": 12, "image_size": 224, "precision": "fp32"}
#: the flags a policy folder's ``config.json`` ``eval`` section fills: (attribute, eval field)
_FOLDER_EVAL = (("execute", "chunk_execute"), ("protocol", "protocol"), ("precision", "precision"),
                ("render_size", "render_size"), ("task_string", "liberoplus_task_string"),
                ("rollout", "liberoplus_rollout"))


def _is_policy_folder(spec: str) -> bool:
    """A directory, or a hub id (``org/name[@rev]``: a slash and no colon, so never ``module:factory``)."""
    from nowwam.policy_folder.spec import is_hub_id

    return spec not in _BUILTIN_POLICIES and (os.path.isdir(spec) or (":" not in spec and "/" in spec
                                                                       and is_hub_id(spec)))


def _policy_fn(spec: str):
    if spec in _BUILTIN_POLICIES:
        return _BUILTIN_POLICIES[spec]
    return _load(spec, "--policy")


def _flag(attribute: str) -> str:
    return {"task_string": "--liberoplus-task-string", "rollout": "--liberoplus-rollout"}.get(
        attribute, "--" + attribute.replace("_", "-"))


def _folder_eval(parser: argparse.ArgumentParser, args: argparse.Namespace, stated: dict[str, Any], folder) -> None:
    """Fill the unset flags from the folder's ``eval`` section; refuse an explicit value it contradicts, by name."""
    for attribute, name in _FOLDER_EVAL:
        if name not in stated:  # a folder from before the field: nothing to agree with
            continue
        value, mine = stated[name], getattr(args, attribute)
        if attribute == "protocol" and value is not None:
            value = renamed_value(str(value), RENAMED_PROTOCOLS, "eval.protocol")
        if mine is not None and value is not None and mine != value:
            parser.error(f"{_flag(attribute)} {mine}: the policy in {folder} is evaluated with eval.{name}={value!r} "
                         f"(its config.json); leave {_flag(attribute)} out, or pass {value}")
        if mine is None:
            setattr(args, attribute, value)


def _folder_policy(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """The folder's picklable factory; fills the CLI's unset recipe and eval values from it, refuses differing ones."""
    from nowwam.policy_folder import RecipeMismatchError, check_recipe, derive_recipe

    try:
        _, folder, doc = policy_folder_factory(args.policy)
    except (FileNotFoundError, ValueError, UnsafePathError) as err:  # a planted link: refused by name, exit 2
        parser.error(f"--policy {args.policy!r}: {err}")
    grip, bench = doc["gripper"], BENCHMARKS[args.benchmark]
    recipe = derive_recipe(doc["config"], doc["encoders"], grip and grip["convention"])
    if grip is None and bench.libero_gripper:  # checked here too: with --workers the policy is built there
        parser.error(f"--policy {args.policy!r}: the policy records no gripper convention (its training data's "
                     "gripper fit neither 'pm1' nor 'unit'), so its gripper dim cannot be mapped to the LIBERO "
                     "simulator's -1 / +1")
    requested = {"data.image_size": args.image_size, "model.chunk_size": args.chunk_size,
                 "data.render_reflections": False if args.no_reflections else None}
    try:
        check_recipe(recipe, requested, where=f"policy in {folder}")
    except RecipeMismatchError as err:
        parser.error(f"--policy: {err}")
    args.image_size = recipe["data.image_size"]
    args.chunk_size = recipe["model.chunk_size"]
    _folder_eval(parser, args, dict(doc["config"].get("eval") or {}), folder)
    reflections = None
    if bench.render_flags:  # RoboCasa renders its own way (--no-reflections is LIBERO's)
        args.no_reflections = not recipe["data.render_reflections"]
        reflections = recipe["data.render_reflections"]
    # the loader re-derives the recipe from the parts it builds and checks it again, in every worker
    expect = {"data.image_size": args.image_size, "model.chunk_size": args.chunk_size,
              "data.render_reflections": reflections}
    precision = args.precision or _DEFAULTS["precision"]
    factory, _, _ = policy_folder_factory(folder, expect=expect, precision=precision)
    # the weights digest names the weights; the recipe (gripper convention included) completes the identity,
    # and neither depends on where the folder sits, so a moved folder resumes its run
    return factory, {"policy": "policy-folder", "policy_recipe": recipe, "precision": precision}


def _protocol(value: str) -> str:
    return renamed_value(value, RENAMED_PROTOCOLS, "--protocol")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m nowwam.eval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", required=True, help="episode log (.jsonl); resumed if it exists")
    parser.add_argument("--table-dir", default=None, help="where to save the success table (default: next to --results)")
    parser.add_argument("--benchmark", choices=sorted(BENCHMARKS), default="libero")
    parser.add_argument("--tasks", nargs="+", default=None,
                        help="RoboCasa: task names or gr1_unified/... ids (default: the 24 protocol tasks)")
    parser.add_argument("--suites", nargs="+", default=None, help="default: the benchmark's four LIBERO suites")
    parser.add_argument("--task-ids", nargs="*", type=int_at_least(0), default=None, help="LIBERO task ids")
    parser.add_argument("--episodes", type=int_at_least(1, LIBERO_INIT_STATES), default=None,
                        help="LIBERO init states per task: the first N of 50 (default: 50); "
                             "RoboCasa: episodes per task")
    parser.add_argument("--init-states", nargs="+", type=init_state_ranges, default=None, metavar="SPEC",
                        help="the init states (RoboCasa: episode seeds) themselves instead of the first N, "
                             "e.g. 10-29 or 0-4 40 45")
    parser.add_argument("--seed", type=int_at_least(0), default=0, help="base seed of the episodes")
    parser.add_argument("--categories", nargs="*", default=None, help="LIBERO-Plus categories to keep")
    parser.add_argument("--limit", type=int_at_least(1), default=None, help="LIBERO-Plus: first N tasks after filtering")
    parser.add_argument("--runnable-only", action="store_true", help="LIBERO-Plus: skip tasks whose assets are missing")
    parser.add_argument("--policy", default="zero",
                        help="zero | random | hold | module:factory | a policy folder (an existing directory) | "
                             "a hub id org/name[@revision] holding one (default: zero)")
    parser.add_argument("--env-fn", default=None)
    parser.add_argument("--workers", type=int_at_least(0), default=0)
    parser.add_argument("--chunk-size", type=int_at_least(1), default=None,
                        help="actions per policy call (default: a policy folder's, else 16)")
    parser.add_argument("--execute", type=int_at_least(1), default=None,
                        help="actions executed before replanning (default: a policy folder's, else 12)")
    parser.add_argument("--protocol", type=_protocol, choices=sorted(EVAL_PROTOCOLS), default=None,
                        help="LIBERO / LIBERO-Plus episode protocol: settle steps and step limits "
                             "(see nowwam.eval.protocol; default: a policy folder's eval.protocol, else standard)")
    parser.add_argument("--max-steps", type=parse_max_steps, default=None,
                        help="standard | long | an int (default: the protocol's)")
    parser.add_argument("--settle-steps", type=int_at_least(0), default=None,
                        help="no-op steps after reset (default: the protocol's on LIBERO, 0 on RoboCasa)")
    parser.add_argument("--precision", choices=PRECISIONS, default=None,
                        help="inference precision of a policy folder's actor (default: its eval.precision, else "
                             "fp32; bf16_fp32_residual: the authors')")
    parser.add_argument("--liberoplus-task-string", dest="task_string", choices=TASK_STRINGS, default=None,
                        help="LIBERO-Plus instruction mode (default: a policy folder's eval.liberoplus_task_string, "
                             "else stripped; verbatim: the authors')")
    parser.add_argument("--liberoplus-rollout", dest="rollout", choices=ROLLOUTS, default=None,
                        help="LIBERO-Plus: how an episode starts (default: a policy folder's, else the protocol's)")
    parser.add_argument("--image-size", type=int_at_least(8), default=None,
                        help="side of the images the policy reads (default: a policy folder's, else 224)")
    parser.add_argument("--render-size", type=int_at_least(8), default=None,
                        help="side the simulator renders at (default: a policy folder's eval.render_size, else the "
                             "benchmark's rule: LIBERO 256 for 224-px images, else the image size; RoboCasa 256)")
    parser.add_argument("--crop-size", type=int_at_least(8), default=None,
                        help="RoboCasa: centre crop of the render (default: 224, or none when --render-size < 224)")
    parser.add_argument("--no-reflections", action="store_true")
    parser.add_argument("--video-dir", default=None)
    parser.add_argument("--videos-per-task", type=int_at_least(0), default=None,
                        help="with --video-dir: film only the first N episodes of each task (default: all); "
                             "the others render only what the policy reads")
    parser.add_argument("--episode-timeout", type=positive_float, default=None)
    parser.add_argument("--retry-errors", action="store_true")
    parser.add_argument("--rerun-changed", action="store_true",
                        help="re-run recorded episodes whose setup (env options, chunking, policy) differs")
    parser.add_argument("--shard", type=shard_arg, default=None, metavar="K/N",
                        help="run the K-th of N blocks of the task list (K = 1..N); merge with `merge`")
    parser.add_argument("--no-progress", action="store_true")
    return parser


def _selection(args: argparse.Namespace) -> dict[str, Any]:
    return {"suites": args.suites, "task_ids": args.task_ids, "tasks": args.tasks, "categories": args.categories,
            "limit": args.limit, "runnable_only": args.runnable_only, "episodes": args.episodes,
            "init_states": args.init_states, "seed": args.seed}


def _check(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    # values argparse cannot check alone; everything is refused before any episode runs
    bench = BENCHMARKS[args.benchmark]
    args.suites = list(bench.default_suites) if args.suites is None else args.suites
    if args.init_states is not None:
        if args.episodes is not None:
            parser.error("pass --episodes or --init-states, not both")
        try:  # ranges checked against the benchmark before they are listed
            args.init_states = expand_init_states(args.init_states, args.benchmark)
        except ValueError as err:
            parser.error(str(err))
    if not bench.task_strings and args.task_string is not None:
        parser.error("--liberoplus-task-string applies to --benchmark liberoplus only")
    if args.rollout is not None and not bench.rollouts:
        parser.error("--liberoplus-rollout applies to --benchmark liberoplus only")
    try:
        bench.protocol(args.protocol)
        bench.check_selection(**_selection(args))
    except ValueError as err:
        parser.error(str(err))


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["merge"]:
        return merge_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    _check(parser, args)
    bench = BENCHMARKS[args.benchmark]
    folder_policy = _folder_policy(parser, args) if _is_policy_folder(args.policy) else None
    if args.execute is None:  # neither the flag nor the folder says: the paper's 12, at most the chunk
        args.execute = min(_DEFAULTS["execute"], args.chunk_size or _DEFAULTS["chunk_size"])
    for name, value in _DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    try:  # the one check of the chunking: the flags, or what a policy folder states
        check_chunking(args.chunk_size, args.execute, names=("--chunk-size", "--execute"))
        choices = EvalChoices(image_size=args.image_size, render_size=args.render_size, protocol=args.protocol,
                              max_steps=args.max_steps, settle_steps=args.settle_steps,
                              reflections=not args.no_reflections, rollout=args.rollout,
                              task_string=args.task_string, crop_size=args.crop_size)
        env_options = bench.env_options(choices)
    except ValueError as err:
        parser.error(str(err))
    policy_fn, policy_setup = folder_policy or (_policy_fn(args.policy), {"policy": args.policy})
    tasks, skipped = bench.list_tasks(**_selection(args))  # skipped: LIBERO-Plus tasks left out, for the table
    if not tasks:
        parser.error("the arguments select no episode")
    try:
        records = evaluate(
            tasks, args.results, policy_fn=policy_fn,
            env_fn=_load(args.env_fn, "--env-fn") if args.env_fn else make_task_env,
            env_options=env_options, num_workers=args.workers, chunk_size=args.chunk_size, execute=args.execute,
            video_dir=args.video_dir, videos_per_task=args.videos_per_task, retry_errors=args.retry_errors,
            episode_timeout=args.episode_timeout, verbose=True, progress=not args.no_progress,
            setup={**policy_setup, "env_fn": args.env_fn or "default"}, rerun_changed=args.rerun_changed,
            shard=args.shard)
    except (SetupMismatchError, UnsafePathError, FolderBusyError, ValueError) as err:
        # ValueError: evaluate()'s own checks (e.g. a policy reading another image size than the envs')
        print(f"error: {err}", file=sys.stderr)
        return 2
    except WorkerStartupError as err:
        print(f"error: {err}", file=sys.stderr)
        return 3
    table_dir = args.table_dir or Path(args.results).parent
    name = "success_table" if args.shard is None else f"success_table.shard-{args.shard[0]}-of-{args.shard[1]}"
    log_path = args.results if args.shard is None else shard_results_path(args.results, *args.shard)
    _write_table([*records, *skipped], table_dir, name, log_path)  # the table names what was not run
    return _exit_status(records)


def _write_table(records, table_dir, name: str, records_path) -> None:
    # the table here; the plots are nowwam.viz's (the evaluation floor does not import it)
    paths = save_table(records, table_dir, name=name)
    for kind in ("txt", "by_task_txt"):
        if kind in paths:
            print(paths[kind].read_text(), end="")
    print(f"table: {paths['txt']}; plots: python -m nowwam.viz plots --records {records_path} --out {table_dir}")


def _exit_status(records) -> int:
    errors = sum(1 for r in records if r.get("error"))
    if errors:
        print(f"{errors} of {len(records)} episode(s) errored (see their 'error' field; "
              "rerun with --retry-errors to retry them)", file=sys.stderr)
        return 1
    return 0


def merge_main(argv: list[str] | None = None) -> int:
    """``python -m nowwam.eval merge --results out/r.jsonl``: check and merge the shards, save the table."""
    parser = argparse.ArgumentParser(prog="python -m nowwam.eval merge", description=merge_main.__doc__)
    parser.add_argument("--results", required=True, help="the --results path the shards were run with")
    parser.add_argument("--table-dir", default=None, help="where to save the success table (default: next to --results)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing merged --results file")
    args = parser.parse_args(argv)
    try:
        records = merge_shards(args.results, overwrite=args.overwrite)
    except (IncompleteEvaluationError, UnsafePathError, FolderBusyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"merged {len(records)} episodes into {args.results}")
    _write_table(records, args.table_dir or Path(args.results).parent, "success_table", args.results)
    return _exit_status(records)


if __name__ == "__main__":
    raise SystemExit(main())
