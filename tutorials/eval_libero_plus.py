"""Evaluate a trained NowWAM run on the LIBERO-Plus protocol and write the Table-2 report.

The full protocol is 10,030 episodes (one trial per task) over seven
perturbation categories and four suites; pick a subset for a quick look::

    python tutorials/eval_libero_plus.py --run outputs/train_libero --suites libero_object \\
        --categories camera noise --per-category 5

The run folder is what ``tutorials/train_libero.py --out`` wrote (``policy.json`` +
``checkpoints/``); the EMA weights and the training normaliser are used. Records
go to ``<out>/liberoplus_records.jsonl`` (rerunning resumes where it stopped) and
the per-suite x per-category success table to ``<out>/liberoplus_table.{txt,md,json}``.
Tasks whose assets are not installed (LIBERO-Plus's extra ``assets.zip``: every
light task, some background and layout tasks) are skipped unless ``--all-tasks``;
the table and ``liberoplus_protocol.json`` say per category how many and which
files they lack. ``--stand-in-assets`` runs them on flagged stand-ins instead
(nowwam.envs.liberoplus.stand_ins: every category offline, those episodes marked
NOT comparable). How an episode starts (``--rollout``, default: the protocol's,
``long`` -> ``authors``) is recorded in every record and in ``liberoplus_protocol.json``.

On a cluster, give every job the same arguments plus ``--shard K/N`` (records go
to ``liberoplus_records.shard-K-of-N.jsonl``), then merge and check them with
``python -m nowwam.eval merge --results <out>/liberoplus_records.jsonl``
(see docs/evaluation.md). The exit status is 1 when some episodes errored.
"""
from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

from nowwam.envs.liberoplus import CATEGORIES, LIBEROPLUS_SUITES, ROLLOUTS, TASK_STRINGS
from nowwam.eval.cli import int_at_least, parse_max_steps, shard_arg
from nowwam.eval.identity import weights_digest
from nowwam.envs.protocol import EVAL_PROTOCOLS, RENAMED_PROTOCOLS
from nowwam.eval.benchmarks import LIBERO_PLUS, EvalChoices
from nowwam.eval.runner import evaluate
from nowwam.eval.table import save_table
from nowwam.eval.task_table import skipped_summary
from nowwam.eval.tasks import liberoplus_eval_tasks
from nowwam.renamed import renamed_value
from nowwam.safe_write import atomic_write
from nowwam.training.bundle import load_policy_bundle
from nowwam.viz import save_report


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="training run folder (train_libero.py --out)")
    p.add_argument("--suites", nargs="+", default=list(LIBEROPLUS_SUITES), choices=LIBEROPLUS_SUITES)
    p.add_argument("--categories", nargs="+", default=list(CATEGORIES), choices=CATEGORIES)
    p.add_argument("--per-category", type=int_at_least(1), default=None, help="first N tasks of each category and suite")
    p.add_argument("--all-tasks", action="store_true", help="also try tasks whose assets are missing (recorded as errors)")
    p.add_argument("--stand-in-assets", action="store_true",
                   help="run the tasks whose files are missing on flagged stand-ins (generated in ~/.cache/nowwam/liberoplus_stand_ins; "
                        "recorded and reported as NOT comparable) instead of skipping them")
    p.add_argument("--workers", type=int_at_least(0), default=0, help="parallel simulator processes")
    p.add_argument("--protocol", choices=list(EVAL_PROTOCOLS), default=None,
                   type=lambda v: renamed_value(v, RENAMED_PROTOCOLS, "--protocol"),
                   help="evaluation protocol (default: the run's eval.protocol)")
    p.add_argument("--rollout", choices=sorted(ROLLOUTS), default=None,
                   help="how an episode starts: 'stored_state' (the stored init state rewrites every joint, as in "
                        "the authors' rollout) or 'perturbed_robot' (robot-init tasks keep their perturbed pose); "
                        "default: the protocol's (long -> stored_state, standard -> perturbed_robot)")
    p.add_argument("--max-steps", type=parse_max_steps, default=None,
                   help="override the protocol's step limit: 'standard', 'long' or an int")
    p.add_argument("--task-string", choices=TASK_STRINGS, default=None,
                   help="LIBERO-Plus instruction: file-name suffix stripped, or verbatim as the authors passed it "
                        "(default: the run's eval.liberoplus_task_string)")
    p.add_argument("--render-size", type=int_at_least(8), default=None,
                   help="render size (default: the run's eval.render_size, else the benchmark's rule from the image size, "
                        "as python -m nowwam.eval does)")
    p.add_argument("--full-render", action=argparse.BooleanOptionalAction, default=None,
                   help="reflections on/off (default: what the policy's training frames were rendered with)")
    p.add_argument("--allow-recipe-mismatch", action="store_true",
                   help="evaluate with render flags other than the training frames' (otherwise an error)")
    p.add_argument("--out", default=None, help="default: the run folder")
    p.add_argument("--videos", action="store_true")
    p.add_argument("--shard", type=shard_arg, default=None, metavar="K/N", help="run the K-th of N blocks of the task list")
    p.add_argument("--rerun-changed", action="store_true", help="re-run recorded episodes run with other settings")
    args = p.parse_args()

    out = Path(args.out or args.run)
    # fail early, with a clear message, on a bad run folder or render flags unlike the training frames'
    expect = None if args.allow_recipe_mismatch else {"data.render_reflections": args.full_render}
    policy, info = load_policy_bundle(args.run, expect=expect)
    image_size = info["encoders"].image_size
    tasks, skipped = [], []  # skipped: one record per task not run (missing files), for the table
    for suite in args.suites:
        for category in args.categories:
            tasks += liberoplus_eval_tasks([suite], [category], runnable_only=not (args.all_tasks or args.stand_in_assets),
                                           limit=args.per_category, skipped=skipped)
    print(f"[eval] {len(tasks)} LIBERO-Plus episodes; checkpoint {info['checkpoint']}")
    max_steps = args.max_steps
    cfg = info["config"]
    reflections = cfg.data.render_reflections if args.full_render is None else args.full_render
    protocol = args.protocol or cfg.eval.protocol
    task_string = args.task_string or cfg.eval.liberoplus_task_string
    # the benchmark's own rules (nowwam.eval.benchmarks): the same env options as python -m nowwam.eval
    render_size = args.render_size if args.render_size is not None else cfg.eval.render_size
    env_options = LIBERO_PLUS.env_options(EvalChoices(image_size=image_size, render_size=render_size,
                                                      protocol=protocol, max_steps=max_steps, reflections=reflections,
                                                      rollout=args.rollout or cfg.eval.liberoplus_rollout,
                                                      task_string=task_string))
    rollout = env_options["rollout"]
    report = {"protocol": protocol, "rollout": rollout, "rollout_means": ROLLOUTS[rollout],
              "settle_steps": env_options["settle_steps"], "max_steps": env_options["max_steps"],
              "task_string": task_string, "render_reflections": reflections, "image_size": image_size,
              "render_size": env_options["render_size"], "episodes": len(tasks), "skipped": skipped_summary(skipped),
              "stand_in_assets": args.stand_in_assets}
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "liberoplus_protocol.json", json.dumps(report, indent=2))  # never through a planted link
    print(f"[eval] protocol {report}")
    policy_fn = functools.partial(_policy, str(args.run))  # picklable: each worker rebuilds the policy
    # the digest of the weights goes into every record and shard manifest: shards of two trainings never merge
    digest = weights_digest(policy)
    if args.workers:
        policy = None  # each worker builds its own (checked against the digest); free this copy
    records = evaluate(
        tasks,
        out / "liberoplus_records.jsonl",
        **({"policy_fn": policy_fn} if args.workers else {"policy": policy}),
        policy_digest=digest,
        env_options={**env_options, **({"stand_in_assets": True} if args.stand_in_assets else {})},
        num_workers=args.workers,
        chunk_size=info["config"].model.chunk_size,
        execute=cfg.eval.chunk_execute,
        video_dir=out / "liberoplus_videos" if args.videos else None,
        verbose=True,
        setup={"checkpoint": str(info["checkpoint"])},
        rerun_changed=args.rerun_changed,
        shard=args.shard,
    )
    name = "liberoplus_table" if args.shard is None else f"liberoplus_table.shard-{args.shard[0]}-of-{args.shard[1]}"
    paths = save_report(records, out, name=name)  # table + plots beside it (plots: the episodes that ran)
    if skipped:  # the table again, with the tasks not run counted per category and their missing files named
        paths.update(save_table([*records, *skipped], out, name=name))
    print(paths["txt"].read_text(), end="")
    errors = sum(1 for r in records if r.get("error"))
    if errors:
        print(f"[eval] {errors} of {len(records)} episodes errored (see their 'error' field)")
    return 1 if errors else 0


def _policy(run: str):
    return load_policy_bundle(run)[0]


if __name__ == "__main__":
    raise SystemExit(main())
