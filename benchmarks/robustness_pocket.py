"""The paper's claim end to end on a CPU: one pocket policy per cell for all of libero_object, then LIBERO-Plus.

For each cell and training seed, ``tutorials/train_libero.py`` trains ONE policy on
scripted demonstrations of all 10 ``libero_object`` tasks (the instruction is the
only thing telling them apart; the demonstrations start from init states 49
downward). The policy folder is then evaluated

1. on the clean suite, 20 held-out init states per task (0-19, never a
   demonstration's: checked before anything runs and again from the dataset's
   generation report), with ``python -m nowwam.eval``;
2. on LIBERO-Plus's ``libero_object`` tasks, all 7 categories, ``--protocol
   long`` (stored-state rollout), on a per-category sample drawn ONCE with a
   fixed seed and written to ``<out>/liberoplus_sample.json``, through the
   Python API (:func:`nowwam.eval.runner.evaluate`; the CLI cannot take an
   explicit task list). Tasks whose asset files are missing run on flagged
   stand-ins; the sample file and every episode record say which.

Cells: ``pocket-current`` (the default recipe), ``pocket-novisual``
(``loss.visual_loss=false``), ``random-current`` (``--no-pocket``). Everything is
resumable: finished steps are skipped by their marker / summary files, an
interrupted training resumes (``train.resume=true``), an interrupted evaluation
resumes from its ``.jsonl`` episode records. Demonstrations and caches are shared
between cells through one ``--cache`` folder.

Run::

    python benchmarks/robustness_pocket.py --out outputs/robustness --dry-run
    python benchmarks/robustness_pocket.py --out outputs/robustness            # the study (days on 2 cores)
    python benchmarks/robustness_pocket.py --out outputs/robustness --table --markdown docs/robustness_table.md \\
        --plot docs/img/robustness.png
    python benchmarks/robustness_pocket.py --out outputs/robustness_quick --quick   # a smoke run, minutes
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ablation_pocket import PAPER as ABLATION_PAPER, wilson  # noqa: E402  (one Wilson interval for both studies)

from nowwam.envs.liberoplus.tasks import CATEGORIES  # noqa: E402  (the one list of LIBERO-Plus categories)

ROOT = Path(__file__).resolve().parents[1]
SUITE = "libero_object"
NUM_INIT_STATES = 50  # LIBERO's stored init states per task (nowwam.demos.generate.NUM_INIT_STATES)
#: cell -> train_libero.py arguments. ``random-current`` is the paper's random-initialisation ablation: the
#: backbone drawn at random (the pocket DiT's architecture; seed 0 draws the very init its pretraining started
#: from), the pretrained VAE and text encoder kept. ``scratch-current`` (not a default cell) has nothing
#: pretrained at all (``--no-pocket``: VAE and text encoder random too).
CELLS = {
    "pocket-current": [],
    "pocket-novisual": ["loss.visual_loss=false"],
    "random-current": ["--random-backbone"],
    "scratch-current": ["--no-pocket"],
}
DEFAULT_CELLS = ("pocket-current", "pocket-novisual", "random-current")
#: the paper's numbers (LIBERO-Plus success, %): its headline and the ablation rows matching the cells
PAPER = {"overall": 87.7, "pocket-current": ABLATION_PAPER["pocket-current"],
         "pocket-novisual": ABLATION_PAPER["pocket-novisual"], "random-current": 58.14, "pretrained-edit": 83.05}
BAR_POOLED, BAR_TASK = 0.70, 0.40  # the clean-suite bar, per seed
#: the study's training scale for one policy over 10 tasks x 12 demonstrations (~18k frames): 10,000 steps of
#: batch 32, ~18 passes over the frames as the single-task default's 5,000 x 16 over 24 demonstrations
STUDY_TRAIN = ["train.steps=10000", "train.batch_size=32", "train.ckpt_every=1000"]
QUICK = {"tasks": [0, 1], "demos": 1, "init_states": [0], "per_category": 1, "seeds": [0], "steps": 20}


def demo_attempt_states(demos: int) -> list[int]:
    """The init states ``train_libero.py --eval-episodes 0`` lets the demonstrations try (its
    ``demo_attempt_states``: the last ``min(2 * demos + 3, 50)`` of the 50, from 49 downward)."""
    count = min(2 * demos + 3, NUM_INIT_STATES)
    return list(range(NUM_INIT_STATES - 1, NUM_INIT_STATES - 1 - count, -1))


def plan(args) -> list[dict]:
    """One entry per (cell, seed): its folders and the commands that train and evaluate it."""
    out = Path(args.out)
    runs = []
    for cell in args.cells:
        for seed in args.seeds:
            run = out / cell / f"seed{seed}"
            train = [sys.executable, str(ROOT / "tutorials" / "train_libero.py"), "--out", str(run / "train"),
                     "--cache", args.cache, "--suite", SUITE, "--tasks", *map(str, args.tasks),
                     "--demos", str(args.demos), "--eval-episodes", "0", *CELLS[cell], f"train.seed={seed}",
                     "train.resume=true", *args.overrides]
            clean = [sys.executable, "-m", "nowwam.eval", "--policy", str(run / "train" / "policy"),
                     "--benchmark", "libero", "--suites", SUITE, "--task-ids", *map(str, args.tasks),
                     "--init-states", *map(str, args.init_states), "--results", str(run / "clean" / "eval_records.jsonl")]
            runs.append({"cell": cell, "seed": seed, "run": run, "train": train, "clean": clean})
    return runs


def draw_sample(args) -> list[dict]:
    """The LIBERO-Plus sample: ``--per-category`` tasks of each category, drawn once (``--sample-seed``), then read back.

    A sample file made with other settings is refused, so that every cell and seed sees the same tasks.
    """
    path = Path(args.out) / "liberoplus_sample.json"
    want = {"suite": SUITE, "seed": args.sample_seed, "per_category": args.per_category}
    if path.exists():
        doc = json.loads(path.read_text())
        got = {k: doc.get(k) for k in want}
        if got != want:
            raise SystemExit(f"{path} was drawn with {got}, not {want}; use another --out")
        return doc["tasks"]
    from nowwam.envs.liberoplus import liberoplus_protocol, runnable_tasks

    everything = liberoplus_protocol([SUITE])
    _, missing = runnable_tasks(everything, None)
    rng = random.Random(args.sample_seed)
    tasks = []
    for category in CATEGORIES:
        pool = sorted((t for t in everything if t.category == category), key=lambda t: t.name)
        if len(pool) < args.per_category:
            raise SystemExit(f"LIBERO-Plus {SUITE} has {len(pool)} {category} tasks, fewer than --per-category "
                             f"{args.per_category}")
        for t in rng.sample(pool, args.per_category):
            tasks.append({"suite": t.suite, "category": category, "name": t.name, "index": t.index,
                          "stand_in_assets": t.name in missing})
    if not args.dry_run:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({**want, "tasks": tasks}, indent=1))
        tmp.replace(path)
    return tasks


def check_held_out(train_states: dict[str, list[int]], init_states: list[int]) -> None:
    """Refuse when a demonstration started from an evaluation init state."""
    overlap = {k: sorted(set(v) & set(init_states)) for k, v in train_states.items() if set(v) & set(init_states)}
    if overlap:
        raise SystemExit(f"demonstrations used evaluation init states {overlap}; the evaluation would not be held out")


def train(entry: dict, args) -> None:
    marker = entry["run"] / "train_done.json"
    if marker.exists():
        print(f"[robustness] {entry['cell']} seed {entry['seed']}: trained, skipped", flush=True)
        return
    print("[robustness] " + " ".join(entry["train"]), flush=True)
    if args.dry_run:
        return
    t0 = time.perf_counter()
    subprocess.run(entry["train"], check=True, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"})
    from nowwam.demos.generate import demo_init_states

    report = json.loads((entry["run"] / "train" / "run_info.json").read_text())["data"]["sources"][0]
    states = demo_init_states(report)
    check_held_out(states, args.init_states)
    marker.write_text(json.dumps({"seconds": time.perf_counter() - t0, "demo_init_states": states}, indent=1))
    print(f"[robustness] {entry['cell']} seed {entry['seed']}: trained in {time.perf_counter() - t0:.0f} s", flush=True)


def eval_clean(entry: dict, args) -> None:
    summary = entry["run"] / "clean" / "summary.json"
    if summary.exists():
        print(f"[robustness] {entry['cell']} seed {entry['seed']}: clean suite done, skipped", flush=True)
        return
    print("[robustness] " + " ".join(entry["clean"]), flush=True)
    if args.dry_run:
        return
    rc = subprocess.run(entry["clean"], cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"}).returncode
    if rc == 0:  # 1: some episodes errored; no summary, the next call resumes (the table counts them as not done)
        summary.write_text(json.dumps({"returncode": rc}))
    else:
        print(f"[robustness] clean evaluation exited {rc}; rerun to resume it", flush=True)


def eval_liberoplus(entry: dict, sample: list[dict], args) -> None:
    folder = entry["run"] / "liberoplus"
    if (folder / "summary.json").exists():
        print(f"[robustness] {entry['cell']} seed {entry['seed']}: LIBERO-Plus done, skipped", flush=True)
        return
    print(f"[robustness] {entry['cell']} seed {entry['seed']}: LIBERO-Plus, {len(sample)} tasks, protocol long, "
          f"stand-ins where assets are missing -> {folder}", flush=True)
    if args.dry_run:
        return
    from nowwam.eval.benchmarks import LIBERO_PLUS
    from nowwam.eval.benchmarks.base import EvalChoices
    from nowwam.eval.policies import policy_folder_factory
    from nowwam.eval.runner import evaluate
    from nowwam.eval.table import save_table
    from nowwam.eval.tasks import EvalTask, episode_seed
    from nowwam.policy_folder import derive_recipe

    _, where, doc = policy_folder_factory(entry["run"] / "train" / "policy")
    grip = doc["gripper"]
    recipe = derive_recipe(doc["config"], doc["encoders"], grip and grip["convention"])
    ev = dict(doc["config"].get("eval") or {})
    expect = {k: recipe[k] for k in ("data.image_size", "model.chunk_size", "data.render_reflections")}
    factory, _, _ = policy_folder_factory(where, expect=expect, precision=ev.get("precision") or "fp32")
    choices = EvalChoices(image_size=recipe["data.image_size"], render_size=ev.get("render_size"), protocol="long",
                          reflections=recipe["data.render_reflections"], task_string=ev.get("liberoplus_task_string"))
    env_options = {**LIBERO_PLUS.env_options(choices), "stand_in_assets": True,
                   "stand_in_cache": str(Path(args.cache) / "liberoplus_stand_ins")}
    tasks = [EvalTask(t["suite"], t["index"], benchmark="liberoplus", name=t["name"], category=t["category"],
                      episode=0, seed=episode_seed(0, t["suite"], t["name"], 0)) for t in sample]
    folder.mkdir(parents=True, exist_ok=True)
    records = evaluate(tasks, folder / "eval_records.jsonl", policy_fn=factory, env_options=env_options,
                       chunk_size=recipe["model.chunk_size"], execute=ev.get("chunk_execute") or 12,
                       setup={"policy": "policy-folder", "policy_recipe": recipe, "sample_seed": args.sample_seed},
                       verbose=True, progress=True)
    save_table(records, folder, name="success_table")
    if not any(r.get("error") for r in records):
        (folder / "summary.json").write_text(json.dumps({"episodes": len(records)}))


# ----------------------------------------------------------------------------------------------------- tables
def _records(path: Path) -> list[dict]:
    from nowwam.eval.records import read_records

    return [r for r in read_records(path) if not r.get("error") and not r.get("skipped")] if path.exists() else []


def fmt(k: int, n: int) -> str:
    """``"70% (14/20) [48, 85]"``: success with its Wilson 95 % interval, or ``-`` without episodes."""
    if not n:
        return "-"
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.0f}% ({k}/{n}) [{100 * lo:.0f}, {100 * hi:.0f}]"


def _render(head: list[str], rows: list[list[str]], markdown: bool) -> str:
    if markdown:
        return "\n".join(["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
                         + ["| " + " | ".join(r) + " |" for r in rows])
    widths = [max(len(x) for x in col) for col in zip(head, *rows)]
    return "\n".join("  ".join(x.ljust(w) for x, w in zip(r, widths)) for r in [head, *rows])


def _status(done: int, planned: int, quick: bool) -> str:
    mark = "QUICK SMOKE RUN (not the study). " if quick else ""
    return mark + ("complete" if done >= planned else f"PARTIAL: {done} of {planned} episodes recorded")


def clean_table(settings: dict, out: Path, markdown: bool = False) -> str:
    """Per task and pooled success per (cell, seed) on the clean suite, with the bar (pooled >= 70 %, every task >= 40 %)."""
    tasks, states = settings["tasks"], settings["init_states"]
    head = ["cell", "seed", *[f"task {t}" for t in tasks], "pooled", "bar"]
    rows, done = [], 0
    for cell in settings["cells"]:
        for seed in settings["seeds"]:
            recs = _records(out / cell / f"seed{seed}" / "clean" / "eval_records.jsonl")
            done += len(recs)
            per = [[r for r in recs if int(r.get("task_id", -1)) == t] for t in tasks]
            k, n = sum(bool(r["success"]) for r in recs), len(recs)
            complete = n == len(tasks) * len(states)
            ok = complete and k / n >= BAR_POOLED and all(sum(bool(r["success"]) for r in p) / len(p) >= BAR_TASK
                                                          for p in per)
            bar = ("pass" if ok else "FAIL") if complete else "-"
            rows.append([cell, str(seed), *[fmt(sum(bool(r["success"]) for r in p), len(p)) for p in per],
                         fmt(k, n), bar])
    planned = len(settings["cells"]) * len(settings["seeds"]) * len(tasks) * len(states)
    title = (f"Clean {SUITE}, {len(tasks)} tasks x {len(states)} held-out init states per seed "
             f"({_status(done, planned, settings.get('quick', False))})")
    return title + "\n\n" + _render(head, rows, markdown)


def liberoplus_cells(settings: dict, out: Path) -> dict[str, dict[str, tuple[int, int]]]:
    """``{cell: {category or "overall": (successes, episodes)}}`` over all seeds."""
    result = {}
    for cell in settings["cells"]:
        recs = [r for seed in settings["seeds"]
                for r in _records(out / cell / f"seed{seed}" / "liberoplus" / "eval_records.jsonl")]
        cats = {c: [r for r in recs if r.get("category") == c] for c in CATEGORIES}
        result[cell] = {c: (sum(bool(r["success"]) for r in v), len(v)) for c, v in cats.items()}
        result[cell]["overall"] = (sum(bool(r["success"]) for r in recs), len(recs))
    return result


def liberoplus_table(settings: dict, out: Path, markdown: bool = False) -> str:
    """Per category and overall LIBERO-Plus success per cell (seeds pooled) with Wilson intervals and the paper's."""
    cells = liberoplus_cells(settings, out)
    head = ["cell", *CATEGORIES, "overall", "paper (LIBERO-Plus)"]
    rows = [[cell, *[fmt(*v[c]) for c in CATEGORIES], fmt(*v["overall"]),
             f"{PAPER[cell]:.2f}" if cell in PAPER else "-"]
            for cell, v in cells.items()]
    done = sum(v["overall"][1] for v in cells.values())
    planned = len(settings["cells"]) * len(settings["seeds"]) * 7 * settings["per_category"]
    title = (f"LIBERO-Plus {SUITE}, protocol long, {settings['per_category']} sampled tasks per category per seed "
             f"(sample seed {settings['sample_seed']}; {_status(done, planned, settings.get('quick', False))})")
    note = (f"Paper: LIBERO-Plus {PAPER['overall']} overall; pretrained {PAPER['pretrained-edit']} vs random "
            f"{PAPER['random-current']} (Edit objective); current {PAPER['pocket-current']} vs no visual loss "
            f"{PAPER['pocket-novisual']}. Episodes on stand-in assets are not comparable to the paper.")
    return title + "\n\n" + _render(head, rows, markdown) + "\n\n" + note


def plot(settings: dict, out: Path, path: str) -> None:
    """A bar per cell and category (and overall) with its Wilson interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = liberoplus_cells(settings, out)
    groups = [*CATEGORIES, "overall"]
    fig, ax = plt.subplots(figsize=(11, 4))
    width = 0.8 / max(len(cells), 1)
    for i, (cell, v) in enumerate(cells.items()):
        xs, ys, lo, hi = [], [], [], []
        for j, g in enumerate(groups):
            k, n = v[g]
            if not n:
                continue
            a, b = wilson(k, n)
            xs.append(j + i * width)
            ys.append(100 * k / n)
            lo.append(100 * k / n - 100 * a)
            hi.append(100 * b - 100 * k / n)
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=3, label=cell)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(groups))], groups)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title("LIBERO-Plus libero_object, Wilson 95 %" + (" (QUICK SMOKE RUN)" if settings.get("quick") else ""))
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------------- snapshot
#: what a later sitting needs to resume a run without retraining it, relative to ``<out>/<cell>/seed<k>/``
SNAPSHOT_FILES = ("train_done.json", "train/loss_curve.csv", "train/policy",  # not run_info.json: local paths
                  "clean/eval_records.jsonl", "clean/summary.json", "liberoplus/eval_records.jsonl",
                  "liberoplus/summary.json")


FROZEN_MARKER = "frozen_parts.json"  # beside train/: the policy's frozen parts left out of a snapshot


def _frozen_part_files(policy: Path) -> dict[str, str]:
    """``{path in the policy folder: sha256}`` of its stored frozen parts (VAE, text encoder, tokenizer)."""
    import hashlib

    from nowwam.policy_folder.folder import PART_FOLDERS

    return {str(p.relative_to(policy)): hashlib.sha256(p.read_bytes()).hexdigest()
            for part in PART_FOLDERS for p in sorted((policy / part).rglob("*")) if p.is_file()}


def _store_shipped_parts(policy: Path, into: Path) -> None:
    """Store the policy's frozen parts into ``into`` as its save did, built from the shipped pocket stack."""
    from nowwam.pocket.shipped import SHIPPED_DIR
    from nowwam.policy_folder import read_document
    from nowwam.policy_folder.folder import store_frozen_parts

    spec = read_document(policy / "config.json")["encoders"]
    spec = replace(spec, **{part: str(SHIPPED_DIR) for part in ("vae", "text_encoder") if getattr(spec, part) == "."})
    image_encoder, text_encoder = spec.build()
    store_frozen_parts(image_encoder, text_encoder, spec, into)


def shipped_frozen_parts(policy: Path) -> dict[str, str] | None:
    """The policy's frozen-part files when they are exactly what the shipped pocket stack stores, else ``None``."""
    import tempfile

    stored = _frozen_part_files(policy)
    if not stored:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        _store_shipped_parts(policy, Path(tmp))
        return stored if _frozen_part_files(Path(tmp)) == stored else None


def restore_frozen_parts(run: Path) -> None:
    """Put back the frozen parts a snapshot left out (``<run>/frozen_parts.json``), checked file by file."""
    marker, policy = run / FROZEN_MARKER, run / "train" / "policy"
    if not marker.exists() or not policy.is_dir():
        return
    want = json.loads(marker.read_text())["files"]
    if _frozen_part_files(policy) == want:
        return
    print(f"[robustness] {policy}: restoring its frozen parts from the shipped pocket stack", flush=True)
    _store_shipped_parts(policy, policy)
    got = _frozen_part_files(policy)
    if got != want:
        bad = sorted(k for k in {*want, *got} if want.get(k) != got.get(k))
        raise SystemExit(f"{policy}: the shipped pocket stack no longer stores this policy's frozen parts ({bad}); "
                         f"remove {run / 'train_done.json'} to retrain the run")


def snapshot(out: Path, dest: Path) -> list[Path]:
    """Copy what resumes the study into ``dest``, in ``out``'s own layout: a later ``--out`` copy of it resumes.

    The settings, the LIBERO-Plus sample and, per run, its marker, loss curve, trained policy
    folder and every episode record; not the checkpoints, caches or demonstrations (rebuilt when needed).
    A policy's frozen parts that the shipped pocket stack stores byte for byte are left out and listed in
    ``<run>/frozen_parts.json``; :func:`restore_frozen_parts` puts them back and checks every file.
    The new snapshot is written beside ``dest`` and swapped in whole, so a kill leaves the old one.

    Returns:
        The files copied, relative to ``dest``.
    """
    from nowwam.safe_write import make_temp_dir_beside, refuse_folder_link

    if not (out / "study.json").exists():
        raise SystemExit(f"{out / 'study.json'} is missing: nothing to snapshot in {out}")
    dest = refuse_folder_link(dest, "snapshot folder")
    dest.parent.mkdir(parents=True, exist_ok=True)
    staging = make_temp_dir_beside(dest, suffix=".snapshot")
    try:
        for name in ("study.json", "liberoplus_sample.json"):
            if (out / name).exists():
                shutil.copy2(out / name, staging / name)
        for run in sorted(p.parent for p in out.glob("*/seed*/train_done.json")):
            rel = run.relative_to(out)
            for name in SNAPSHOT_FILES:
                src, dst = run / name, staging / rel / name
                if src.is_symlink():
                    raise SystemExit(f"{src} is a link; a snapshot copies files only")
                if src.is_dir() and name == "train/policy":
                    shipped = shipped_frozen_parts(src)
                    if shipped:  # reproducible from the repository: listed, not copied
                        (staging / rel).mkdir(parents=True, exist_ok=True)
                        (staging / rel / FROZEN_MARKER).write_text(json.dumps(
                            {"source": "nowwam/pocket/shipped", "files": shipped}, indent=1))
                    skip = {Path(k).parts[0] for k in shipped} if shipped else set()
                    shutil.copytree(src, dst, symlinks=True, ignore=lambda d, names: [
                        n for n in names if Path(d) == src and n in skip])
                elif src.is_dir():
                    shutil.copytree(src, dst, symlinks=True)
                elif src.is_file():
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(src, dst)
        old = dest.with_name(dest.name + ".old")
        if dest.exists():
            dest.rename(old)
        staging.rename(dest)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return sorted(p.relative_to(dest) for p in dest.rglob("*") if p.is_file())


# ----------------------------------------------------------------------------------------------------- main
def settings_of(args) -> dict:
    return {"cells": list(args.cells), "seeds": list(args.seeds), "tasks": list(args.tasks), "demos": args.demos,
            "init_states": list(args.init_states), "per_category": args.per_category,
            "sample_seed": args.sample_seed, "overrides": list(args.overrides), "quick": args.quick}


def record_settings(args) -> None:
    """``<out>/study.json``: what the runs share; a later call with other settings (cells, seeds aside) is refused."""
    path = Path(args.out) / "study.json"
    now = settings_of(args)
    if path.exists():
        old = json.loads(path.read_text())
        diff = [k for k in now if k not in ("cells", "seeds") and old.get(k) != now[k]]
        if diff:
            raise SystemExit(f"{args.out} holds runs made with other settings ({', '.join(diff)}); use another --out")
        now["cells"] = [c for c in CELLS if c in {*old["cells"], *now["cells"]}]
        now["seeds"] = sorted({*old["seeds"], *now["seeds"]})
    if not args.dry_run:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(now, indent=1))


def init_state_list(text: str) -> list[int]:
    """``"0-19"`` or ``"3"`` -> the init states."""
    lo, _, hi = text.partition("-")
    states = list(range(int(lo), int(hi or lo) + 1))
    if not states or states[0] < 0 or states[-1] >= NUM_INIT_STATES:
        raise argparse.ArgumentTypeError(f"init states {text!r} not within 0-{NUM_INIT_STATES - 1}")
    return states


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--cells", nargs="+", default=list(DEFAULT_CELLS), choices=list(CELLS),
                   help=f"default: {' '.join(DEFAULT_CELLS)}")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds (default: 0 1)")
    p.add_argument("--tasks", type=int, nargs="+", default=None, help="libero_object task ids (default: all 10)")
    p.add_argument("--demos", type=int, default=None, help="scripted demonstrations per task (default 12; at most "
                   "13, so that their init states 49 downward stay clear of 0-19)")
    p.add_argument("--init-states", type=init_state_list, default=None, help="held-out init states (default 0-19)")
    p.add_argument("--per-category", type=int, default=None, help="LIBERO-Plus tasks per category (default 40)")
    p.add_argument("--sample-seed", type=int, default=0)
    p.add_argument("--cache", default=str(Path.home() / ".cache" / "nowwam"))
    p.add_argument("--quick", action="store_true", help="a smoke run in minutes (2 tasks, 1 demo, 20 steps, "
                   "1 init state, 1 LIBERO-Plus task per category, seed 0); its tables say so")
    p.add_argument("--dry-run", action="store_true", help="list the runs, run nothing")
    p.add_argument("--table", action="store_true", help="only print the tables of what is recorded")
    p.add_argument("--markdown", help="also write the tables as Markdown to this file")
    p.add_argument("--plot", help="also draw the LIBERO-Plus bars to this .png")
    p.add_argument("--snapshot", help="copy what resumes the study (settings, sample, trained policies, every "
                   "episode record; no checkpoints or caches) to this folder, in --out's layout; copying it "
                   "back to an --out resumes there")
    return p


def parse(argv=None):
    p = build_parser()
    args, extra = p.parse_known_args(argv)
    bad = [x for x in extra if "=" not in x or x.startswith("-")]
    if bad:
        p.error(f"unknown arguments {bad} (config overrides look like section.field=value)")
    q = QUICK if args.quick else {}
    args.seeds = args.seeds if args.seeds is not None else q.get("seeds", [0, 1])
    args.tasks = args.tasks if args.tasks is not None else q.get("tasks", list(range(10)))
    args.demos = args.demos if args.demos is not None else q.get("demos", 12)
    args.init_states = args.init_states if args.init_states is not None else q.get("init_states", list(range(20)))
    args.per_category = args.per_category if args.per_category is not None else q.get("per_category", 40)
    args.overrides = [*extra, f"train.steps={QUICK['steps']}"] if args.quick else [*STUDY_TRAIN, *extra]
    if bad := [t for t in args.tasks if not 0 <= t <= 9]:
        p.error(f"--tasks {bad}: libero_object has tasks 0-9")
    if args.demos < 1:
        p.error(f"--demos {args.demos}: need at least 1")
    if args.per_category < 1:
        p.error(f"--per-category {args.per_category}: need at least 1")
    if not args.quick and args.per_category < 40:
        p.error(f"--per-category {args.per_category}: the study needs >= 40 tasks per category (--quick for less)")
    overlap = sorted(set(demo_attempt_states(args.demos)) & set(args.init_states))
    if overlap:
        p.error(f"--demos {args.demos}: the demonstrations may start from init states {overlap}, which the "
                f"evaluation uses; lower --demos or choose other --init-states")
    if args.markdown and not args.markdown.endswith(".md"):
        p.error(f"--markdown {args.markdown}: expected a .md file")
    if args.plot and not args.plot.endswith(".png"):
        p.error(f"--plot {args.plot}: expected a .png file")
    return args


def main(argv=None) -> int:
    args = parse(argv)
    out = Path(args.out)
    if not args.table:
        record_settings(args)
        sample = draw_sample(args)
        print(f"[robustness] LIBERO-Plus sample: {len(sample)} tasks "
              f"({sum(t['stand_in_assets'] for t in sample)} on stand-in assets) -> {out / 'liberoplus_sample.json'}",
              flush=True)
        print(f"[robustness] demonstrations may start from init states {demo_attempt_states(args.demos)}; "
              f"evaluation init states {args.init_states}", flush=True)
        t0 = time.perf_counter()
        entries = plan(args)
        # clean scores of every cell first (train, then the 200 held-out episodes), LIBERO-Plus after: a
        # partial study then already compares the cells on the clean suite
        for i, entry in enumerate(entries, 1):
            print(f"[robustness] run {i}/{len(entries)}: {entry['cell']} seed {entry['seed']} "
                  f"({time.perf_counter() - t0:.0f} s so far)", flush=True)
            train(entry, args)
            if not args.dry_run:
                restore_frozen_parts(entry["run"])  # a run copied from a snapshot
            eval_clean(entry, args)
        for entry in entries:
            if not args.dry_run:
                restore_frozen_parts(entry["run"])
            eval_liberoplus(entry, sample, args)
        if args.dry_run:
            return 0
    path = out / "study.json"
    if not path.exists():
        raise SystemExit(f"{path} is missing: nothing has run in {out}")
    settings = json.loads(path.read_text())
    print(clean_table(settings, out) + "\n\n" + liberoplus_table(settings, out))
    if args.markdown:
        Path(args.markdown).write_text(clean_table(settings, out, True) + "\n\n" + liberoplus_table(settings, out, True)
                                       + "\n")
    if args.plot:
        plot(settings, out, args.plot)
    if args.snapshot:
        files = snapshot(out, Path(args.snapshot))
        print(f"[robustness] snapshot of {out}: {len(files)} files -> {args.snapshot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
