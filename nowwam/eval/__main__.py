"""Command line: ``python -m nowwam.eval --results out/r.jsonl --suites libero_goal ...``.

Runs (or resumes) an evaluation and prints / saves the success table
(``python -m nowwam.viz plots --records ...`` draws its plots).
``--benchmark robocasa [--tasks NAME ...]`` runs the RoboCasa GR1 tabletop
protocol (24 tasks x 50 seeded episodes; needs the RoboCasa interpreter,
``$NOWWAM_ROBOCASA_PYTHON``). ``--policy`` takes ``zero``, ``random``, ``hold`` (repeat the state: RoboCasa's no-op),
``module:factory`` (a zero-argument callable returning a TensorDict policy), a policy folder
(an existing directory written by ``NowWAMPolicy.save_pretrained`` / ``export_policy``) or a hub id
holding one (``org/name`` or ``org/name@revision``, downloaded once, then loaded by every worker from
the local snapshot). A folder's recipe applies: ``--image-size``, ``--chunk-size``, ``--execute`` and
the reflections default to what it was trained with (``eval.chunk_execute`` for ``--execute``), a
different explicit value is refused, and its gripper convention maps the actions to the simulator's
-1 / +1. ``--env-fn`` takes ``module:function``.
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

from nowwam.eval.cli import (expand_init_states, init_state_ranges, int_at_least, parse_max_steps, positive_float,
                             shard_arg)
from nowwam.eval.policies import ConstantChunkPolicy, HoldStatePolicy, RandomChunkPolicy, policy_folder_factory
from nowwam.envs.protocol import EVAL_PROTOCOLS, RENAMED_PROTOCOLS
from nowwam.eval.runner import WorkerStartupError, evaluate
from nowwam.eval.setup import SetupMismatchError
from nowwam.eval.shard import IncompleteEvaluationError, merge_shards, shard_results_path
from nowwam.eval.table import save_table
from nowwam.eval.tasks import (
    LIBERO_INIT_STATES,
    LIBERO_SUITES,
    libero_tasks,
    liberoplus_eval_tasks,
    make_task_env,
    robocasa_tasks,
)
from nowwam.folder_lock import FolderBusyError
from nowwam.modules.precision import PRECISIONS
from nowwam.renamed import renamed_value
from nowwam.safe_write import UnsafePathError

__all__ = ["build_parser", "main", "merge_main"]

_LIBEROPLUS_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")  # nowwam.envs.liberoplus, no import
_LIBEROPLUS_CATEGORIES = ("camera", "robot", "language", "light", "background", "noise", "layout")


def _load(spec: str, flag: str):
    module, _, name = spec.partition(":")
    if not name:
        raise SystemExit(f"{flag}: expected module:attribute, got {spec!r}")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as err:
        raise SystemExit(f"{flag} {spec!r}: {type(err).__name__}: {err}") from None


_BUILTIN_POLICIES = {"zero": ConstantChunkPolicy, "random": RandomChunkPolicy, "hold": HoldStatePolicy}
#: the chunking and image size of a policy that states none (the NowWAM paper's 16 / 12, 224 px)
_DEFAULTS = {"chunk_size": 16, "execute": 12, "image_size": 224}


def _is_policy_folder(spec: str) -> bool:
    """A directory, or a hub id (``org/name[@rev]``: a slash and no colon, so never ``module:factory``)."""
    from nowwam.policy_folder.spec import is_hub_id

    return spec not in _BUILTIN_POLICIES and (os.path.isdir(spec) or (":" not in spec and "/" in spec
                                                                       and is_hub_id(spec)))


def _policy_fn(spec: str):
    if spec in _BUILTIN_POLICIES:
        return _BUILTIN_POLICIES[spec]
    return _load(spec, "--policy")


def _folder_policy(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """The folder's picklable factory; fills the CLI's unset recipe values from it, refuses differing ones."""
    from nowwam.policy_folder import RecipeMismatchError, check_recipe, derive_recipe

    try:
        _, folder, doc = policy_folder_factory(args.policy)
    except (FileNotFoundError, ValueError) as err:
        parser.error(f"--policy {args.policy!r}: {err}")
    grip = doc["gripper"]
    recipe = derive_recipe(doc["config"], doc["encoders"], grip and grip["convention"])
    if grip is None and args.benchmark != "robocasa":  # checked here too: with --workers the policy is built there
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
    if args.execute is None:
        stated = doc["config"].get("eval", {}).get("chunk_execute", _DEFAULTS["execute"])
        args.execute = min(int(stated), args.chunk_size)
    reflections = None
    if args.benchmark != "robocasa":  # RoboCasa renders its own way (--no-reflections is LIBERO's)
        args.no_reflections = not recipe["data.render_reflections"]
        reflections = recipe["data.render_reflections"]
    # the loader re-derives the recipe from the parts it builds and checks it again, in every worker
    expect = {"data.image_size": args.image_size, "model.chunk_size": args.chunk_size,
              "data.render_reflections": reflections}
    factory, _, _ = policy_folder_factory(folder, expect=expect, precision=args.precision)
    # the weights digest names the weights; the recipe (gripper convention included) completes the identity,
    # and neither depends on where the folder sits, so a moved folder resumes its run
    return factory, {"policy": "policy-folder", "policy_recipe": recipe, "precision": args.precision}


def _protocol(value: str) -> str:
    return renamed_value(value, RENAMED_PROTOCOLS, "--protocol")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m nowwam.eval", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", required=True, help="episode log (.jsonl); resumed if it exists")
    parser.add_argument("--table-dir", default=None, help="where to save the success table (default: next to --results)")
    parser.add_argument("--benchmark", choices=["libero", "liberoplus", "robocasa"], default="libero")
    parser.add_argument("--tasks", nargs="+", default=None,
                        help="RoboCasa: task names or gr1_unified/... ids (default: the 24 protocol tasks)")
    parser.add_argument("--suites", nargs="+", default=["libero_spatial", "libero_object", "libero_goal", "libero_10"])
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
                             "(see nowwam.eval.protocol; default: standard)")
    parser.add_argument("--max-steps", type=parse_max_steps, default=None,
                        help="standard | long | an int (default: the protocol's)")
    parser.add_argument("--settle-steps", type=int_at_least(0), default=None,
                        help="no-op steps after reset (default: the protocol's on LIBERO, 0 on RoboCasa)")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32",
                        help="inference precision of a policy folder's actor (bf16_fp32_residual: the authors')")
    parser.add_argument("--image-size", type=int_at_least(8), default=None,
                        help="side of the images the policy reads (default: a policy folder's, else 224)")
    parser.add_argument("--render-size", type=int_at_least(8), default=256)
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


def _check(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    # values argparse cannot check alone; everything is refused before any episode runs
    if args.execute is not None and args.chunk_size is not None and args.execute > args.chunk_size:
        parser.error(f"--execute {args.execute} must be <= --chunk-size {args.chunk_size}")
    if args.init_states is not None:
        if args.episodes is not None:
            parser.error("pass --episodes or --init-states, not both")
        try:  # ranges checked against the benchmark before they are listed
            args.init_states = expand_init_states(args.init_states, args.benchmark)
        except ValueError as err:
            parser.error(str(err))
    if args.benchmark == "robocasa":
        if args.protocol is not None:
            parser.error("--protocol applies to LIBERO / LIBERO-Plus only")
        for flag in ("categories", "limit", "task_ids"):
            if getattr(args, flag) is not None:
                parser.error(f"--{flag.replace('_', '-')} does not apply to --benchmark robocasa (use --tasks)")
        from nowwam.envs.robocasa.tasks import resolve_task

        for name in args.tasks or ():
            try:
                resolve_task(name, strict=not name.startswith("gr1_unified/"))
            except ValueError as err:
                parser.error(f"--tasks: {err}")
        return
    if args.tasks is not None:
        parser.error("--tasks applies to --benchmark robocasa only")
    known = LIBERO_SUITES if args.benchmark == "libero" else _LIBEROPLUS_SUITES
    bad = [s for s in args.suites if s not in known]
    if bad:
        parser.error(f"--suites: unknown {args.benchmark} suite(s) {bad}; choose from {', '.join(known)}")
    if args.benchmark == "libero":
        for flag in ("categories", "limit"):
            if getattr(args, flag) is not None:
                parser.error(f"--{flag} applies to --benchmark liberoplus only")
        if args.task_ids is not None:
            for suite in args.suites:
                out = [t for t in args.task_ids if t >= LIBERO_SUITES[suite]]
                if out:
                    parser.error(f"--task-ids {out} out of range for {suite} (0..{LIBERO_SUITES[suite] - 1})")
    else:
        if args.task_ids is not None:
            parser.error("--task-ids applies to --benchmark libero; use --categories / --limit for liberoplus")
        bad = [c for c in args.categories or () if c.lower() not in _LIBEROPLUS_CATEGORIES]
        if bad:
            parser.error(f"--categories: unknown {bad}; choose from {', '.join(_LIBEROPLUS_CATEGORIES)}")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["merge"]:
        return merge_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    _check(parser, args)
    folder_policy = None
    if _is_policy_folder(args.policy):
        folder_policy = _folder_policy(parser, args)  # before the env options: the folder's recipe fills them
    for name, value in _DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.execute > args.chunk_size:
        parser.error(f"--execute {args.execute} must be <= --chunk-size {args.chunk_size}")
    protocol = EVAL_PROTOCOLS[args.protocol or "standard"]
    settle = 0 if args.benchmark == "robocasa" else protocol["settle_steps"]
    episodes = args.init_states if args.init_states is not None else (args.episodes or 50)
    env_options = {
        "max_steps": protocol["max_steps"] if args.max_steps is None else args.max_steps,
        "settle_steps": settle if args.settle_steps is None else args.settle_steps,
        "image_size": args.image_size,
        "render_size": args.render_size,
    }
    if args.benchmark == "liberoplus":  # how an episode starts: the protocol's rollout (long: the authors')
        from nowwam.eval.tasks import liberoplus_rollout

        env_options["rollout"] = liberoplus_rollout(args.protocol or "standard")
    if args.benchmark == "robocasa":
        if args.no_reflections:
            parser.error("--no-reflections applies to LIBERO / LIBERO-Plus only")
        crop = args.crop_size if args.crop_size is not None else (224 if args.render_size >= 224 else None)
        if crop is not None and crop > args.render_size:
            parser.error(f"--crop-size {crop} must be <= --render-size {args.render_size}")
        env_options["crop_size"] = crop
    elif args.crop_size is not None:
        parser.error("--crop-size applies to --benchmark robocasa only")
    if args.no_reflections:
        from nowwam.envs.sim_hooks import RenderOptions

        env_options["render"] = RenderOptions(reflections=False)
    if folder_policy is not None:
        policy_fn, policy_setup = folder_policy
    else:
        policy_fn, policy_setup = _policy_fn(args.policy), {"policy": args.policy}
    env_fn = _load(args.env_fn, "--env-fn") if args.env_fn else make_task_env
    skipped: list = []  # --runnable-only: a record per LIBERO-Plus task left out, for the table
    if args.benchmark == "libero":
        tasks = libero_tasks(args.suites, task_ids=args.task_ids, episodes=episodes, seed=args.seed)
    elif args.benchmark == "robocasa":
        tasks = robocasa_tasks(args.tasks, episodes=episodes, seed=args.seed)
    else:
        tasks = liberoplus_eval_tasks(suites=args.suites, categories=args.categories, runnable_only=args.runnable_only,
                                      limit=args.limit, seed=args.seed, skipped=skipped)
    if not tasks:
        parser.error("the arguments select no episode")
    try:
        records = evaluate(
            tasks,
            args.results,
            policy_fn=policy_fn,
            env_fn=env_fn,
            env_options=env_options,
            num_workers=args.workers,
            chunk_size=args.chunk_size,
            execute=args.execute,
            video_dir=args.video_dir,
            videos_per_task=args.videos_per_task,
            retry_errors=args.retry_errors,
            episode_timeout=args.episode_timeout,
            verbose=True,
            progress=not args.no_progress,
            setup={**policy_setup, "env_fn": args.env_fn or "default"},
            rerun_changed=args.rerun_changed,
            shard=args.shard,
        )
    except SetupMismatchError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except WorkerStartupError as err:
        print(f"error: {err}", file=sys.stderr)
        return 3
    except (UnsafePathError, FolderBusyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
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
