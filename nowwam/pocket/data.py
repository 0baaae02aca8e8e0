"""Pretraining frames for the pocket stack: LIBERO scenes rendered from many states.

No demonstrations are needed: each task is reset to several of its benchmark
init states and the arm is moved, either by the scripted pick-and-place expert
(with position noise; only on tasks whose goal it understands) or by a smooth
random walk, and both cameras are rendered every few control steps. The
caption of a frame is its task's instruction.

The frames are rendered by worker processes (one simulator each), one task per
job, and every finished task is written to its own ``.npz`` at once, so an
interrupted run resumes at the first missing task. Task files are keyed by the
per-task settings (so sets with other task lists share them); a frame set's
folder is keyed by the fingerprint of the whole :class:`RenderConfig` and its
``dataset.json`` is written last: an existing ``dataset.json`` means the set is
complete.
"""
from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from nowwam.pocket.captions import PRETRAIN_SUITES
from nowwam.progress_bar import progress_bar

__all__ = ["RenderConfig", "PocketFrames", "render_task", "render_frames", "load_frames"]

_FORMAT = 1
_MANIFEST = "dataset.json"


@dataclass(frozen=True)
class RenderConfig:
    """What to render (everything here is part of the fingerprint).

    Attributes:
        suites: LIBERO suites; every task of each is rendered.
        task_ids: restrict every suite to these task ids (``None``: all).
        libero90_stride: render every k-th libero_90 task (2: 45 tasks covering its
            scenes; 1: all 90), applied when ``task_ids`` is None.
        episodes_per_task: init states visited per task (spread over the benchmark's 50).
        frames_per_episode: frames kept per episode (both cameras each).
        steps_between_frames: control steps between two kept frames.
        scripted_fraction: share of episodes driven by the scripted expert
            where the task supports it (the rest: random walk).
        image_size: side of each camera image (the tutorial's resolution).
        reflections: render reflections (about 2x slower; off like the tutorial's default).
        seed: motion noise seed.
    """

    suites: tuple[str, ...] = PRETRAIN_SUITES
    task_ids: tuple[int, ...] | None = None
    libero90_stride: int = 2
    episodes_per_task: int = 6
    frames_per_episode: int = 8
    steps_between_frames: int = 12
    scripted_fraction: float = 0.5
    image_size: int = 64
    reflections: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("episodes_per_task", "frames_per_episode", "steps_between_frames", "libero90_stride"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"RenderConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if not 0.0 <= self.scripted_fraction <= 1.0:
            raise ValueError(f"RenderConfig.scripted_fraction must be in [0, 1], got {self.scripted_fraction!r}")
        if self.image_size < 16 or self.image_size % 16:
            raise ValueError(f"RenderConfig.image_size must be a multiple of 16 (>= 16), got {self.image_size!r}")
        if not self.suites:
            raise ValueError("RenderConfig.suites is empty")

    def fingerprint(self) -> str:
        """Short hash of the config (and the file format).

        Examples:
            >>> RenderConfig().fingerprint() == RenderConfig(seed=1).fingerprint()
            False
        """
        blob = json.dumps({"format": _FORMAT, **asdict(self)}, sort_keys=True, default=list)
        return hashlib.sha256(blob.encode()).hexdigest()[:12]

    def task_fingerprint(self) -> str:
        """Hash of what one task's frames depend on (not which tasks are in the set).

        Frame sets that differ only in their task lists share rendered tasks.

        Examples:
            >>> RenderConfig(suites=("libero_goal",)).task_fingerprint() == RenderConfig().task_fingerprint()
            True
        """
        per_task = {k: v for k, v in asdict(self).items() if k not in ("suites", "task_ids", "libero90_stride")}
        blob = json.dumps({"format": _FORMAT, **per_task}, sort_keys=True, default=list)
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


@dataclass
class PocketFrames:
    """Rendered frames in memory.

    Attributes:
        images: ``uint8 [N, 3, S, 2S]``, agent view left, wrist camera right
            (the layout :func:`~nowwam.modules.encoders.concat_cameras` gives).
        task_index: ``int64 [N]`` index into ``instructions``.
        episode: ``int64 [N]`` global episode id (frames of one episode share it).
        instructions: one caption per task.
        tasks: ``[(suite, task_id)]`` aligned with ``instructions``.
        fingerprint: the :class:`RenderConfig` fingerprint.
    """

    images: torch.Tensor
    task_index: torch.Tensor
    episode: torch.Tensor
    instructions: list[str]
    tasks: list[tuple[str, int]] = field(default_factory=list)
    fingerprint: str = ""

    def __len__(self) -> int:
        return int(self.images.shape[0])

    def split(self, held_out: float = 0.1, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """``(train_idx, held_out_idx)``: whole episodes are held out, never single frames.

        Examples:
            >>> f = PocketFrames(torch.zeros(40, 3, 16, 32, dtype=torch.uint8), torch.zeros(40, dtype=torch.long),
            ...                  torch.arange(40) // 4, ["x"])
            >>> tr, ho = f.split(0.2)
            >>> len(tr), len(ho), set(f.episode[ho].tolist()) & set(f.episode[tr].tolist())
            (32, 8, set())
        """
        episodes = self.episode.unique()
        g = torch.Generator().manual_seed(seed)
        n_hold = max(1, round(held_out * len(episodes))) if held_out > 0 else 0
        hold = episodes[torch.randperm(len(episodes), generator=g)[:n_hold]]
        is_held = torch.isin(self.episode, hold)
        return (~is_held).nonzero().flatten(), is_held.nonzero().flatten()


# -- rendering (runs in the worker processes) ------------------------------------------
def _random_walk(rng: np.random.Generator, prev: np.ndarray) -> np.ndarray:
    # smooth (AR(1)) position / rotation commands, gripper flipping now and then
    a = prev.copy()
    a[:3] = 0.85 * prev[:3] + 0.5 * rng.normal(size=3)
    a[3:6] = 0.85 * prev[3:6] + 0.1 * rng.normal(size=3)
    if rng.random() < 0.05:
        a[6] = -a[6]
    return np.clip(a, -1.0, 1.0)


def render_task(job: tuple[str, int, dict]) -> dict:
    """Render one task: ``(suite, task_id, config dict) -> {"agent", "wrist", "episode", ...}``."""
    from nowwam.demos.generate import LiberoTask, task_spec
    from nowwam.demos.scripted_expert import ExpertConfig, PickPlaceExpert, UnsupportedTaskError

    suite, task_id, cfg_dict = job
    cfg = RenderConfig(**{**cfg_dict, "suites": tuple(cfg_dict["suites"]),
                          "task_ids": None if cfg_dict["task_ids"] is None else tuple(cfg_dict["task_ids"])})
    t0 = time.time()
    spec = task_spec(suite, task_id)
    steps = cfg.frames_per_episode * cfg.steps_between_frames
    task = LiberoTask(spec, max_steps=steps + 1, fast_render=not cfg.reflections)
    seed = int(hashlib.sha256(f"{cfg.seed}/{suite}/{task_id}".encode()).hexdigest()[:8], 16)
    rng = np.random.default_rng(seed)
    n_init = len(spec.init_states)
    agent, wrist, episode, modes = [], [], [], []
    try:
        for e in range(cfg.episodes_per_task):
            init = (e * n_init) // cfg.episodes_per_task  # spread over the benchmark's init states
            obs = task.reset(init)
            expert = None
            if rng.random() < cfg.scripted_fraction:
                try:
                    expert = PickPlaceExpert(task.env, ExpertConfig(noise=0.3, seed=int(rng.integers(2**31))))
                    expert.reset(obs)
                except UnsupportedTaskError:
                    expert = None
            modes.append("scripted" if expert is not None else "random")
            action = np.zeros(7)
            action[6] = -1.0
            for t in range(steps):
                if t % cfg.steps_between_frames == 0:
                    agent.append(task.render("agentview", cfg.image_size))
                    wrist.append(task.render("robot0_eye_in_hand", cfg.image_size))
                    episode.append(e)
                action = expert.act(obs) if expert is not None else _random_walk(rng, action)
                obs, _, _, _ = task.env.step(action)
    finally:
        task.close()
    return {"suite": suite, "task_id": int(task_id), "instruction": spec.instruction,
            "agent": np.stack(agent), "wrist": np.stack(wrist), "episode": np.asarray(episode, dtype=np.int64),
            "modes": modes, "seconds": time.time() - t0}


def _task_file(tasks_dir: Path, suite: str, task_id: int) -> Path:
    return tasks_dir / f"{suite}_{task_id:03d}.npz"


def _save_task(tasks_dir: Path, result: dict) -> None:
    path = _task_file(tasks_dir, result["suite"], result["task_id"])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, agent=result["agent"], wrist=result["wrist"], episode=result["episode"],
             meta=np.array(json.dumps({k: result[k] for k in ("suite", "task_id", "instruction", "modes", "seconds")})))
    os.replace(tmp, path)  # a crash never leaves a half-written task file under the final name


def _jobs(cfg: RenderConfig) -> list[tuple[str, int]]:
    from nowwam.pocket.captions import libero_instructions

    counts = {s: len(v) for s, v in libero_instructions(cfg.suites).items()}
    jobs = []
    for suite in cfg.suites:
        if cfg.task_ids is not None:
            ids = cfg.task_ids
        else:
            ids = range(0, counts[suite], cfg.libero90_stride if suite == "libero_90" else 1)
        for i in ids:
            if not 0 <= i < counts[suite]:
                raise ValueError(f"task id {i} out of range for {suite} ({counts[suite]} tasks)")
            jobs.append((suite, int(i)))
    return jobs


def render_frames(cfg: RenderConfig, root: str | os.PathLike, *, workers: int = 2, progress: bool = True) -> Path:
    """Render (or reuse) the frames of ``cfg``; returns the frame-set folder ``root/frames_<fingerprint>``.

    Rendered tasks are kept in ``root/tasks_<task fingerprint>`` and shared by
    every frame set with the same per-task settings.

    Args:
        cfg: what to render.
        root: parent folder of the frame sets.
        workers: simulator processes (0: render in this process).
        progress: show a tqdm bar (one tick per task).
    """
    folder = Path(root) / f"frames_{cfg.fingerprint()}"
    if (folder / _MANIFEST).exists():
        return folder
    tasks_dir = Path(root) / f"tasks_{cfg.task_fingerprint()}"
    folder.mkdir(parents=True, exist_ok=True)
    tasks_dir.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(asdict(cfg), indent=1, default=list))
    jobs = _jobs(cfg)
    todo = [j for j in jobs if not _task_file(tasks_dir, *j).exists()]
    cfg_dict = asdict(cfg)
    bar = progress_bar(total=len(jobs), initial=len(jobs) - len(todo), desc="[pocket] render tasks", unit="task",
               disable=not progress, dynamic_ncols=True)
    t0 = time.time()
    payload = [(s, i, cfg_dict) for s, i in todo]
    if workers and len(payload) > 1:
        # spawn: a forked MuJoCo/EGL context is not safe to reuse
        with mp.get_context("spawn").Pool(min(workers, len(payload)), maxtasksperchild=8) as pool:
            for result in pool.imap_unordered(render_task, payload):
                _save_task(tasks_dir, result)
                bar.update(1)
                bar.set_postfix_str(f"{result['suite']} {result['task_id']}", refresh=False)
    else:
        for job in payload:
            _save_task(tasks_dir, render_task(job))
            bar.update(1)
    bar.close()
    frames = sum(int(np.load(_task_file(tasks_dir, *j))["episode"].shape[0]) for j in jobs)
    manifest = {"format": _FORMAT, "fingerprint": cfg.fingerprint(), "tasks_dir": tasks_dir.name,
                "tasks": [list(j) for j in jobs],
                "frames": frames, "render_seconds": round(time.time() - t0, 1)}
    tmp = folder / (_MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, folder / _MANIFEST)
    return folder


def load_frames(folder: str | os.PathLike) -> PocketFrames:
    """Read a complete frame set written by :func:`render_frames`."""
    folder = Path(folder)
    manifest_path = folder / _MANIFEST
    if not manifest_path.exists():
        raise FileNotFoundError(f"{folder} is not a complete pocket frame set (no {_MANIFEST}); render it first.")
    manifest = json.loads(manifest_path.read_text())
    tasks_dir = folder.parent / manifest["tasks_dir"]
    images, task_index, episode, instructions, tasks = [], [], [], [], []
    for k, (suite, task_id) in enumerate(manifest["tasks"]):
        with np.load(_task_file(tasks_dir, suite, task_id)) as z:
            meta = json.loads(str(z["meta"]))
            both = np.concatenate([z["agent"], z["wrist"]], axis=2)  # [n, S, 2S, 3]
            images.append(torch.from_numpy(both).permute(0, 3, 1, 2).contiguous())
            task_index.append(torch.full((both.shape[0],), k, dtype=torch.long))
            episode.append(torch.from_numpy(z["episode"]) + 10_000 * k)
        instructions.append(meta["instruction"])
        tasks.append((suite, int(task_id)))
    return PocketFrames(torch.cat(images), torch.cat(task_index), torch.cat(episode), instructions, tasks,
                        manifest["fingerprint"])
