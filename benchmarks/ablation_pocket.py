"""The paper's visual-objective ablation at pocket scale: a resumable runner and its table.

Cells: backbone {random, pocket-pretrained} x objective {current denoising
s = 0.25, uniform sigma, no visual loss, clean-only, future target t+16, and
(not in the paper) current denoising at a 10x smaller weight}. Each
cell is trained and evaluated by ``tutorials/train_libero.py`` (the same scripted
demonstrations, the same held-out evaluation init states and seeds for every
cell) for one or more training seeds; ``--perturb`` then evaluates the cell's
policy again under offline perturbations (camera pose, sensor noise, light; see
:mod:`nowwam.envs.perturbations`) on the same tasks and init states.

Everything is resumable: a run whose ``eval_summary.json`` exists is skipped, an
interrupted run resumes from its newest checkpoint (``train.resume``), and a
perturbation evaluation resumes from its episode records. Run it in pieces
(``--cells``, ``--seeds``, ``--perturb``) and print the table of what is done
with ``--table`` (Wilson 95 % intervals over all seeds' episodes, the paper's
LIBERO-Plus numbers beside them).

Run::

    python tutorials/pretrain_pocket.py                       # the pocket stack, once
    python benchmarks/ablation_pocket.py --dry-run            # list the runs
    python benchmarks/ablation_pocket.py --cells pocket-current random-current --seeds 0 1 --perturb camera noise light
    python benchmarks/ablation_pocket.py --table --markdown docs/ablation_table.md
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: objective -> train_libero.py overrides
OBJECTIVES = {
    "current": [],  # the default: current-frame denoising, shifted sigma with s = 0.25
    "uniform": ["loss.sigma_sampling=uniform"],
    "novisual": ["loss.visual_loss=false"],
    "clean": ["loss.sigma_sampling=clean"],
    # ImageWAM-style: denoise the latent 16 frames ahead (clamped to the episode), actions read the clean current frame
    # (its target table is read from un-augmented latents, so this cell trains without the default augmentation)
    "future16": ["loss.visual_target=future", "loss.target_offset=16", "data.augment=none"],
    # not in the paper: NowWAM with a 10x smaller denoising weight, to tell "denoising hurts" from "its weight is
    # too large for a model this small" (the denoising MSE is ~40x the action MSE here)
    "lowvis": ["loss.lambda_vis=0.05"],
}
BACKBONES = {"random": ["--no-pocket"], "pocket": []}
#: offline perturbation category -> the spec every episode of that category gets (mid-range levels)
PERTURBATIONS = {
    "camera": {"type": "camera", "level": 3},
    "noise": {"type": "sensor_noise", "kind": "gaussian_blur", "severity": 3},
    "light": {"type": "light", "level": 3},
}
#: the paper's LIBERO-Plus success (%) for the matching ablation rows (its Table "ablations"). Its random-init rows
#: use the "Edit" objective (random 58.14 vs pretrained 83.05) or no visual loss (50.55 vs 75.81).
PAPER = {"pocket-current": 84.97, "pocket-uniform": 83.46, "pocket-novisual": 78.73, "pocket-clean": 77.48,
         "pocket-future16": 82.89, "random-novisual": 50.55}


def cells() -> list[str]:
    return [f"{b}-{o}" for b in BACKBONES for o in OBJECTIVES]


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of ``k`` successes in ``n`` trials.

    Examples:
        >>> [round(x, 3) for x in wilson(10, 20)]
        [0.299, 0.701]
        >>> wilson(0, 0)
        (0.0, 1.0)
    """
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def run_cell(cell: str, seed: int, args, extra: list[str]) -> Path:
    """Train + evaluate one cell and seed with the tutorial (skipped when its summary exists)."""
    backbone, objective = cell.split("-", 1)
    out = Path(args.out) / cell / f"seed{seed}"
    if (out / "eval_summary.json").exists():
        print(f"[ablation] {cell} seed {seed}: done, skipped", flush=True)
        return out
    cmd = [sys.executable, str(ROOT / "tutorials" / "train_libero.py"), "--out", str(out), "--cache", args.cache,
           "--suite", args.suite, "--tasks", *map(str, args.tasks), "--eval-episodes", str(args.episodes),
           *(["--demos", str(args.demos)] if args.demos is not None else []),
           *BACKBONES[backbone], f"train.seed={seed}", *OBJECTIVES[objective], *extra]
    print("[ablation] " + " ".join(cmd), flush=True)
    if not args.dry_run:
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=ROOT)
        print(f"[ablation] {cell} seed {seed}: {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def perturb_cell(run: Path, category: str, args) -> Path | None:
    """Evaluate a finished run's policy under one offline perturbation (resumable from its records)."""
    folder = run / f"perturb_{category}"
    if (folder / "summary.json").exists():
        print(f"[ablation] {run} {category}: done, skipped", flush=True)
        return folder
    print(f"[ablation] {run}: perturbation {category} {PERTURBATIONS[category]}", flush=True)
    if args.dry_run:
        return None
    from nowwam.envs.protocol import protocol_env_options
    from nowwam.eval.runner import evaluate
    from nowwam.viz import save_report
    from nowwam.eval.tasks import libero_tasks
    from nowwam.training.bundle import load_policy_bundle

    policy, info = load_policy_bundle(run)
    cfg = info["config"]
    tasks = libero_tasks([args.suite], task_ids=args.tasks, episodes=args.perturb_episodes or args.episodes, seed=1000,
                         options={"perturbations": [PERTURBATIONS[category]]})
    options = protocol_env_options(cfg.eval.protocol, render_reflections=cfg.data.render_reflections)
    size = info["encoders"].image_size
    records = evaluate(tasks, folder / "eval_records.jsonl", policy=policy,
                       env_options={"image_size": size, "render_size": size, **options},
                       chunk_size=cfg.model.chunk_size, execute=cfg.eval.chunk_execute,
                       setup={"checkpoint": str(info["checkpoint"])}, verbose=True)
    print(save_report(records, folder)["txt"].read_text(), end="")
    errors = [r for r in records if r.get("error")]
    if errors:  # no summary: the next call retries nothing silently, the table leaves the cell out
        print(f"[ablation] {run} {category}: {len(errors)} episode(s) errored, first: {errors[0]['error'][:300]}")
        return None
    summary = {"episodes": len(records), "successes": sum(bool(r["success"]) for r in records),
               "perturbation": PERTURBATIONS[category]}
    (folder / "summary.json").write_text(json.dumps(summary, indent=2))
    return folder


def check_study_settings(args, extra: list[str]) -> None:
    """Record what every run of ``--out`` shares; refuse to mix runs made with other settings.

    Finished runs are skipped by name (cell and seed), so rerunning into the same
    folder with, say, other ``--demos`` or overrides would silently pool
    incomparable runs in one table. ``study.json`` holds the settings of the first
    call; a later call with different ones stops and names the difference.
    """
    settings = {"suite": args.suite, "tasks": list(args.tasks), "episodes": args.episodes, "demos": args.demos,
                "overrides": sorted(extra)}
    path = Path(args.out) / "study.json"
    if path.exists():
        try:
            recorded = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise SystemExit(f"{path} is unreadable ({exc}); fix or remove it") from exc
        if not isinstance(recorded, dict):
            raise SystemExit(f"{path} is unreadable (a JSON {type(recorded).__name__}, not an object); fix or remove it")
        diff = {k: (recorded.get(k), v) for k, v in settings.items() if recorded.get(k) != v}
        if diff:
            detail = ", ".join(f"{k}: {old!r} there, {new!r} now" for k, (old, new) in diff.items())
            raise SystemExit(f"{args.out} holds runs made with other settings ({detail}); "
                             "use another --out for these")
        return
    if not args.dry_run:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(settings, indent=2))
        tmp.replace(path)


def _pooled(paths) -> tuple[int, int, int]:
    k = n = runs = 0
    for path in paths:
        s = json.loads(path.read_text())
        k, n, runs = k + s["successes"], n + s["episodes"], runs + 1
    return k, n, runs


def table(args, markdown: bool = False) -> str:
    """Success per cell (all seeds pooled) with Wilson 95 % intervals; one column per perturbation."""
    def fmt(k, n):
        if not n:
            return "-"
        lo, hi = wilson(k, n)
        return f"{100 * k / n:.0f}% ({k}/{n}) [{max(0.0, 100 * lo):.0f}, {min(100.0, 100 * hi):.0f}]"

    head = ["cell", "seeds", "clean LIBERO", *[f"{c}" for c in PERTURBATIONS], "paper (LIBERO-Plus)"]
    rows = []
    for cell in cells():
        summaries = [json.loads(p.read_text()) for p in sorted((Path(args.out) / cell).glob("seed*/eval_summary.json"))]
        if not summaries:
            continue
        k, n, seeds = sum(s["successes"] for s in summaries), sum(s["episodes"] for s in summaries), len(summaries)
        per_seed = [f"{s['successes']}/{s['episodes']}" for s in summaries]
        cols = [fmt(*_pooled(sorted((Path(args.out) / cell).glob(f"seed*/perturb_{c}/summary.json")))[:2])
                for c in PERTURBATIONS]
        rows.append([cell, f"{seeds} ({', '.join(per_seed)})", fmt(k, n), *cols,
                     f"{PAPER[cell]:.2f}" if cell in PAPER else "-"])
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        lines += ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join(lines)
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows)] if rows else [len(h) for h in head]
    return "\n".join("  ".join(str(x).ljust(w) for x, w in zip(r, widths)) for r in [head, *rows])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", nargs="+", default=cells(), choices=cells())
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--tasks", type=int, nargs="+", default=[0])
    p.add_argument("--demos", type=int, default=None,
                   help="scripted demonstrations per task (default: the tutorial's)")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per task and run "
                   "(init states 0..N-1, never used by the demonstrations)")
    p.add_argument("--perturb", nargs="*", default=[], choices=sorted(PERTURBATIONS),
                   help="also evaluate each run under these offline perturbations")
    p.add_argument("--perturb-episodes", type=int, default=None,
                   help="episodes per task and perturbation (default: --episodes; the same init states, first N)")
    p.add_argument("--out", default="outputs/ablation_pocket")
    p.add_argument("--cache", default=str(Path.home() / ".cache" / "nowwam"))
    p.add_argument("--dry-run", action="store_true", help="print the runs, run nothing")
    p.add_argument("--table", action="store_true", help="only print the table of finished runs")
    p.add_argument("--markdown", help="also write the table as Markdown to this file")
    args, extra = p.parse_known_args(argv)
    if len(args.tasks) * args.episodes < 20:
        p.error(f"{len(args.tasks)} task(s) x {args.episodes} episodes = fewer than 20 evaluation episodes per cell")
    bad = [x for x in extra if "=" not in x or x.startswith("-")]
    if bad:
        p.error(f"unknown arguments {bad} (config overrides look like section.field=value)")
    if not args.table:
        check_study_settings(args, extra)
        for cell in args.cells:
            for seed in args.seeds:
                run = run_cell(cell, seed, args, extra)
                for category in args.perturb:
                    perturb_cell(run, category, args)
    print(table(args))
    if args.markdown:
        Path(args.markdown).write_text(table(args, markdown=True) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
