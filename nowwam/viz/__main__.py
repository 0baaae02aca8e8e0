"""Command line: ``python -m nowwam.viz {plots,training,report} ...``.

* ``plots --records RUN/eval_records.jsonl [--out DIR]``: evaluation PNGs beside the records;
* ``training RUN_DIR [--out PNG]``: training curves from the run's CSV logs;
* ``report RUN_DIR [--out HTML]``: the self-contained HTML run report;
* ``attention RUN_DIR [--suite S --tasks 0 --episodes 1 --layers 0 1 --head H]``: roll the run's
  policy out in LIBERO and save attention strips / videos (``RUN_DIR/attention_maps``).

Every file is written with :func:`nowwam.safe_write.atomic_write`; an ``--out``
folder (or the folder of an ``--out`` file) that is a symlink leading elsewhere
is refused (:func:`~nowwam.safe_write.refuse_folder_link`), so nothing is
written where a planted link points.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nowwam.safe_write import UnsafePathError, refuse_folder_link
from nowwam.viz.eval_plots import save_eval_plots
from nowwam.viz.report import write_report
from nowwam.viz.train_plots import plot_training


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nowwam.viz", description="Plots and reports of NowWAM runs.")
    sub = parser.add_subparsers(dest="command", required=True)
    plots = sub.add_parser("plots", help="evaluation plots from the harness's JSONL records")
    plots.add_argument("--records", required=True, help="eval_records.jsonl")
    plots.add_argument("--out", help="output folder (default: beside the records)")
    training = sub.add_parser("training", help="training curves from a run folder's CSV logs")
    training.add_argument("run_dir")
    training.add_argument("--out", help="PNG path (default: RUN_DIR/training_curves.png)")
    report = sub.add_parser("report", help="self-contained HTML report of a run folder")
    report.add_argument("run_dir")
    report.add_argument("--out", help="HTML path (default: RUN_DIR/report.html)")
    report.add_argument("--records", help="records file (default: RUN_DIR/eval_records.jsonl)")
    report.add_argument("--max-videos", type=int, default=3)
    att = sub.add_parser("attention", help="roll out a run's policy in LIBERO and save its attention maps")
    att.add_argument("run_dir")
    att.add_argument("--suite", default="libero_object")
    att.add_argument("--tasks", type=int, nargs="+", default=[0])
    att.add_argument("--episodes", type=int, default=1, help="episodes per task")
    att.add_argument("--max-steps", default="standard", help="'standard', 'long' or an int")
    att.add_argument("--layers", type=int, nargs="+", help="expert layers to average (default: all)")
    att.add_argument("--head", type=int, help="one attention head (default: mean of heads)")
    att.add_argument("--out", help="output folder (default: RUN_DIR/attention_maps)")
    args = parser.parse_args(argv)
    try:
        if args.out and args.command in ("plots", "attention"):
            refuse_folder_link(args.out, "--out folder")
        elif args.out:
            refuse_folder_link(Path(args.out).parent, "folder of --out")
        if args.command == "plots":
            out = Path(args.out) if args.out else Path(args.records).parent
            for name, path in save_eval_plots(args.records, out).items():
                print(f"[viz] {name}: {path}")
        elif args.command == "training":
            print(f"[viz] training curves: {plot_training(args.run_dir, args.out)}")
        elif args.command == "attention":
            from nowwam.eval.tasks import libero_tasks
            from nowwam.viz.rollout import record_attention

            tasks = libero_tasks([args.suite], task_ids=args.tasks, episodes=args.episodes, seed=1000)
            max_steps = int(args.max_steps) if str(args.max_steps).isdigit() else args.max_steps
            for entry in record_attention(args.run_dir, tasks, args.out, env_options={"max_steps": max_steps},
                                          layers=args.layers, head=args.head):
                print(f"[viz] attention: {entry['strip']} ({entry['calls']} replanning steps)")
        else:
            print(f"[viz] report: {write_report(args.run_dir, args.out, max_videos=args.max_videos, records=args.records)}")
    except (FileNotFoundError, ValueError, UnsafePathError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
