"""One self-contained HTML page per run: config, data, model size, curves, success, rollouts.

Everything is embedded (images and videos as base64 ``data:`` URIs), so the
page is a single file that can be mailed or attached to an issue. The run
folder is the one ``tutorials/train_libero.py --out RUN`` leaves:
``config.json``, ``policy.json``, ``run_info.json``, ``logs/``,
``checkpoints/``, ``eval_records.jsonl``, ``videos/`` and ``attention/``;
whatever is missing is reported as missing on the page.

A run folder may come from someone else: only files that resolve inside it
are read or embedded (a ``../../`` entry of ``attention.json`` or a symlinked
image is named on the page and left out), and the page and its plots are
written with :func:`nowwam.safe_write.atomic_write`, never through a planted
link.
"""
from __future__ import annotations

import base64
import html
import json
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from nowwam.safe_write import atomic_write, is_inside, resolve_inside

from nowwam.eval.table import success_table, table_rows

__all__ = ["count_checkpoint_parameters", "write_report"]

log = logging.getLogger(__name__)

_MIME = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg", ".mp4": "video/mp4", ".webm": "video/webm"}
_STYLE = """
body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1150px;color:#222}
h1{font-size:1.6em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;font-size:.9em}td,th{border:1px solid #bbb;padding:.25em .6em;text-align:right}
th{background:#f2f2f2}td:first-child,th:first-child{text-align:left}
img,video{max-width:100%;border:1px solid #ddd;margin:.3em 0}
.missing{color:#a33;font-style:italic}.kv td{text-align:left}figure{margin:.6em 0}
figcaption{font-size:.85em;color:#555}.media{min-width:420px;image-rendering:pixelated}
.plots{display:flex;flex-wrap:wrap;gap:.8em}.plots figure{flex:1 1 45%}pre{background:#f7f7f7;padding:.6em;overflow:auto;font-size:.8em}
"""


def _refused(run: Path, path: Path) -> str | None:
    """Why ``path`` may not be read into the page of ``run`` (it resolves outside it), or None."""
    if is_inside(path, run):
        return None
    why = f"{path.relative_to(run) if path.is_relative_to(run) else path} resolves outside the run folder; not embedded"
    log.warning("report of %s: %s (to %s)", run, why, path.resolve())
    return why


def _embed(run: Path, path: Path, caption: str = "", media: bool = False) -> str:
    refused = _refused(run, path)
    if refused:
        return _missing(refused)
    mime = _MIME.get(path.suffix.lower())
    if mime is None:
        return _missing(f"cannot embed {path.name}: unknown media type {path.suffix!r}")
    if not path.is_file():
        return _missing(f"missing {path.name}")
    data = base64.b64encode(path.read_bytes()).decode()
    if mime.startswith("video"):
        tag = f'<video class="media" controls loop muted src="data:{mime};base64,{data}"></video>'
    else:
        cls = ' class="media"' if media else ""
        tag = f'<img{cls} alt="{html.escape(path.name)}" src="data:{mime};base64,{data}">'
    cap = f"<figcaption>{html.escape(caption or path.name)}</figcaption>"
    return f"<figure>{tag}{cap}</figure>"


def _missing(what: str) -> str:
    return f'<p class="missing">{html.escape(what)}</p>'


def _kv(rows: dict[str, Any]) -> str:
    body = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>" for k, v in rows.items())
    return f'<table class="kv">{body}</table>'


def _read_json(run: Path, path: Path, kind: type = dict) -> Any:
    """The JSON ``kind`` at ``path``; None when it is missing or resolves outside ``run`` (never read then)."""
    if not path.is_file() or _refused(run, path):
        return None
    try:
        value = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON ({err})") from err
    if not isinstance(value, kind):
        raise ValueError(f"{path} holds a JSON {type(value).__name__}, expected a {'list' if kind is list else 'object'}")
    return value


def count_checkpoint_parameters(path: str | os.PathLike) -> int:
    """Parameters of the model in a trainer checkpoint (loaded with ``weights_only=True``, memory-mapped)."""
    import torch

    if Path(path).is_dir():  # a sharded (FSDP) checkpoint: the sizes are in DCP's metadata, no tensor is read
        from nowwam.training.checkpoint_sharded import read_dcp_metadata

        meta = read_dcp_metadata(path).state_dict_metadata
        return sum(m.size.numel() for k, m in meta.items() if k.startswith("model.") and hasattr(m, "size"))
    state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    model = state.get("model", state) if isinstance(state, dict) else None
    if not isinstance(model, dict):
        raise ValueError(f"{path}: no model state dict in this checkpoint")
    return sum(t.numel() for t in model.values() if hasattr(t, "numel"))


def _success_html(records) -> str:
    # the harness's own cells (nowwam.eval.table_rows): the page never drifts from success_table.txt
    header, rows = table_rows(success_table(records))
    head = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(v)}</td>" for v in row) + "</tr>" for row in rows)
    return f'<table class="success"><tr>{head}</tr>{body}</table>'


def _model_section(run: Path, info: dict | None) -> str:
    from nowwam.training.checkpoint import latest_checkpoint

    rows = {}
    if info and "parameters" in info:
        rows["parameters"] = f"{info['parameters'] / 1e6:.3f} M"
    else:
        ckpt = latest_checkpoint(run / "checkpoints") if (run / "checkpoints").is_dir() else None
        if ckpt is not None and not _refused(run, Path(ckpt)):  # a checkpoint linked from elsewhere is not read
            rows["parameters"] = f"{count_checkpoint_parameters(ckpt) / 1e6:.3f} M (from {ckpt.name})"
    if info:
        rows.update({k: v for k, v in info.get("model", {}).items()})
    return _kv(rows) if rows else _missing("no run_info.json and no checkpoint: model size unknown")


def write_report(run_dir: str | os.PathLike, path: str | os.PathLike | None = None, *, max_videos: int = 3,
                 records: str | os.PathLike | None = None) -> Path:
    """Write ``RUN/report.html`` (or ``path``) for the run folder ``run_dir``.

    Training curves and evaluation plots are (re)drawn from the logs and
    records into ``RUN/plots/``; up to ``max_videos`` rollout videos and
    attention overlays are embedded. A corrupt records file raises.
    """
    from nowwam.viz.eval_plots import load_records, save_eval_plots
    from nowwam.viz.train_plots import plot_training

    run = Path(run_dir)
    if not run.is_dir():
        raise FileNotFoundError(f"run folder {run} does not exist")
    out = run / "report.html" if path is None else Path(path)
    plots = resolve_inside(run / "plots", run, "plots folder")  # a plots/ linked elsewhere would be written there
    config = _read_json(run, run / "config.json")
    bundle = _read_json(run, run / "policy.json")
    info = _read_json(run, run / "run_info.json")
    parts = [f"<h1>NowWAM run report: {html.escape(run.resolve().name)}</h1>",
             f"<p>{html.escape(str(run.resolve()))} &mdash; written {time.strftime('%Y-%m-%d %H:%M:%S')}</p>"]

    parts.append('<h2 id="config">Config</h2>')
    if config:
        summary = {f"{section}.{k}": v for section in ("model", "train") for k, v in config.get(section, {}).items()
                   if k in ("backbone", "head", "pretrained", "expert_width", "chunk_size", "steps", "batch_size", "lr",
                            "ema_decay", "seed")}
        parts.append(_kv(summary))
        parts.append(f"<details><summary>full config.json</summary><pre>{html.escape(json.dumps(config, indent=2))}</pre></details>")
    else:
        parts.append(_missing("no config.json in the run folder"))

    parts.append('<h2 id="data">Data</h2>')
    data_rows = dict((info or {}).get("data", {}))
    if bundle:
        enc = bundle.get("encoders", {})
        data_rows.update({f"encoders.{k}": v for k, v in enc.items() if k in ("backbone", "image_size", "vae", "text_encoder")})
        if bundle.get("gripper"):
            data_rows["gripper"] = bundle["gripper"]
    parts.append(_kv(data_rows) if data_rows else _missing("no run_info.json / policy.json: data unknown"))

    parts.append('<h2 id="model">Model</h2>')
    parts.append(_model_section(run, info))

    parts.append('<h2 id="curves">Training curves</h2>')
    try:
        with tempfile.TemporaryDirectory() as scratch:  # drawn aside, then moved in without following a link
            drawn = plot_training(run, Path(scratch) / "training_curves.png")
            curves = atomic_write(plots / "training_curves.png", drawn.read_bytes(), root=run)
        parts.append(_embed(run, curves, "losses (raw, smoothed), learning rate, eval"))
    except FileNotFoundError as err:
        parts.append(_missing(str(err)))

    parts.append('<h2 id="success">Evaluation</h2>')
    records_path = Path(records) if records is not None else run / "eval_records.jsonl"
    refused = None if records is not None else _refused(run, records_path)  # --records is the caller's own choice
    if refused:
        parts.append(_missing(refused))
    elif records_path.is_file() or records is not None:
        recs = load_records(records_path)
        parts.append(f"<p>{len(recs)} episodes from {html.escape(records_path.name)}</p>")
        parts.append(_success_html(recs))
        figures = [_embed(run, plot, name.replace("_", " ")) for name, plot in save_eval_plots(recs, plots).items()]
        parts.append(f'<div class="plots">{"".join(figures)}</div>')
    else:
        parts.append(_missing(f"no evaluation records ({records_path.name}) in the run folder"))

    parts.append('<h2 id="rollouts">Rollouts</h2>')
    videos = sorted(p for p in (run / "videos").glob("*") if p.suffix.lower() in _MIME)[:max_videos] \
        if (run / "videos").is_dir() else []
    rollouts = "".join(_embed(run, v, f"rollout {v.stem}", media=True) for v in videos)
    parts.append(f'<div class="plots">{rollouts}</div>')
    if not videos:
        parts.append(_missing("no rollout videos in the run folder"))

    parts.append('<h2 id="attention">Attention over rollouts</h2>')
    index = _read_json(run, run / "attention" / "attention.json", list) or []
    for entry in index[:max_videos]:
        if not isinstance(entry, dict):
            raise ValueError(f"{run / 'attention' / 'attention.json'}: entry {entry!r} is not an object")
        name = str(entry.get("name", "?"))
        caption = f"{entry.get('instruction') or name}: {entry.get('calls')} replanning steps, grid {entry.get('grid')}"
        parts.append(f"<h3>{html.escape(name)}</h3>")
        for key in ("strip", "video"):
            # names read from a file of the folder: a "../../" entry or a link out of it is refused
            file = run / "attention" / str(entry.get(key, ""))
            parts.append(_embed(run, file, f"{key}: {caption}", media=key == "video"))
    if not index:
        parts.append(_missing("no attention maps in the run folder (attention/attention.json)"))

    page = f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>NowWAM report {html.escape(run.name)}</title>" \
           f"<style>{_STYLE}</style></head><body>{''.join(parts)}</body></html>"
    # a crash never leaves half a report; a report.html planted as a link out of the run is refused
    return atomic_write(out, page, root=run if path is None else None)
