"""Generate scripted LIBERO demonstrations in the LeRobot v2.x layout.

Each attempt resets the task to one of its benchmark init states, lets the
scene settle (no-op steps, gripper open, not recorded), and runs
:class:`~nowwam.demos.scripted_expert.PickPlaceExpert` until the env reports
success or the step limit. Only successful episodes are written.

Rendering dominates the cost on CPU (~0.1-0.2 s per camera frame against
~15 ms per control step), so an attempt runs without cameras and saves the
physics state of every stored step; only a successful attempt is rendered,
by setting those states back one by one (no re-simulation, so nothing can
diverge). ``frame_stride=k`` stores every k-th control step. ``workers=n`` hands the
rendering to ``n`` processes while the physics goes on here, in order, so the
dataset does not depend on ``n``.

Stored per frame (the LeRobot LIBERO schema, ``physical-intelligence/libero``):

* ``image`` / ``wrist_image``: agent-view and wrist cameras, ``uint8 [H, W, 3]``,
  rotated 180 degrees like the standard LIBERO loop and
  :func:`nowwam.envs.make_libero_env` (``flip_image=True``);
* ``state``: eef position (3) + axis-angle (3) + gripper qpos (2), ``float32``;
* ``actions``: the expert's 7-dim OSC_POSE command at that step, ``float32``
  (delta position 3, delta axis-angle 3, gripper -1 open / +1 close);
* ``timestamp``, ``frame_index``, ``episode_index``, ``index``, ``task_index``
  (written by :class:`nowwam.data.LeRobotWriter`).

With ``frame_stride > 1`` the stored action is still the single-step command
issued at the stored frame (the observation -> action mapping stays exact;
consecutive stored actions are ``k`` control steps apart).

CLI::

    python -m nowwam.demos.generate --suite libero_object --tasks 0 1 --episodes 5 --out DIR

A ``generation_report.json`` next to ``meta/`` records attempts, successes and
the init state of every kept episode per task (:func:`demo_init_states` reads
them back). Keep demonstrations and evaluation on disjoint init states, as
LIBERO's protocol expects: ``init_states=tail_init_states(n)`` takes the
demonstrations from the tail of the 50 stored states while
:func:`nowwam.eval.libero_tasks` evaluates on the head.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from nowwam.demos.scripted_expert import ExpertConfig, Phase, PickPlaceExpert
from nowwam.progress import shown

__all__ = [
    "TaskSpec",
    "EpisodeResult",
    "GenerationReport",
    "LiberoTask",
    "demo_init_states",
    "run_episode",
    "generate_demos",
    "main",
    "tail_init_states",
]

_log = logging.getLogger(__name__)

#: Init states LIBERO stores per task.
NUM_INIT_STATES = 50


def tail_init_states(count: int, num_states: int = NUM_INIT_STATES) -> list[int]:
    """The last ``count`` init states, from the end: the demonstration side of a head/tail split.

    Examples:
        >>> tail_init_states(3)
        [49, 48, 47]
    """
    if not 1 <= count <= num_states:
        raise ValueError(f"count must be in 1..{num_states}, got {count}")
    return list(range(num_states - 1, num_states - 1 - count, -1))


def demo_init_states(dataset: str | os.PathLike) -> dict[str, list[int]]:
    """``{"suite/task_id": init states of the kept episodes}`` from a dataset's ``generation_report.json``.

    This is what :func:`nowwam.eval.evaluate` takes as ``train_init_states=``
    to warn when an evaluation reuses a training state.
    """
    path = Path(dataset)
    path = path / "generation_report.json" if path.is_dir() else path
    tasks = json.loads(path.read_text()).get("tasks", [])
    out: dict[str, list[int]] = {}
    for task in tasks:
        out.setdefault(f"{task['suite']}/{task['task_id']}", []).extend(int(s) for s in task.get("init_states", []))
    return {k: sorted(set(v)) for k, v in out.items()}

#: LIBERO's control frequency (Hz): one action per 50 ms.
CONTROL_FREQ = 20
CAMERAS = {"image": "agentview", "wrist_image": "robot0_eye_in_hand"}
_NOOP = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0])


@dataclass
class TaskSpec:
    """One LIBERO task: suite, index, instruction and init states."""

    suite: str
    task_id: int
    instruction: str
    bddl_file: str
    init_states: np.ndarray


@dataclass
class EpisodeResult:
    """Outcome of one expert rollout.

    Attributes:
        success: the env's ``_check_success()`` became true.
        steps: control steps taken (settling excluded).
        frames: stored features ``{name: [T, ...] array}`` (empty when not recording).
        log: the expert's phase log.
    """

    success: bool
    steps: int
    frames: dict[str, np.ndarray] = field(default_factory=dict)
    log: list[str] = field(default_factory=list)


@dataclass
class GenerationReport:
    """Per-task attempts / successes of :func:`generate_demos`."""

    tasks: list[dict] = field(default_factory=list)

    def summary(self) -> str:
        lines = [f"{'suite':15s} {'task':>4s} {'ok':>3s}/{'try':<3s} {'rate':>5s}  instruction"]
        for t in self.tasks:
            rate = t["successes"] / max(t["attempts"], 1)
            lines.append(f"{t['suite']:15s} {t['task_id']:4d} {t['successes']:3d}/{t['attempts']:<3d} {rate:5.0%}  {t['instruction']}")
        return "\n".join(lines)


def _setup_libero() -> None:
    from nowwam.envs._mujoco_gl import ensure_headless_gl
    from nowwam.envs.paths import ASSETS_ENV_VAR, configure_libero_paths

    ensure_headless_gl()
    if os.environ.get(ASSETS_ENV_VAR):
        configure_libero_paths(assets=os.environ[ASSETS_ENV_VAR])
    from torchrl.envs.libs.libero import _ensure_libero_config

    _ensure_libero_config()


def task_spec(suite: str, task_id: int) -> TaskSpec:
    """Look up a LIBERO task (instruction, BDDL file, init states)."""
    _setup_libero()
    from libero.libero import benchmark, get_libero_path

    suites = benchmark.get_benchmark_dict()
    if suite not in suites:
        raise ValueError(f"unknown LIBERO suite {suite!r}; available: {sorted(suites)}")
    bench = suites[suite]()
    if not 0 <= int(task_id) < bench.n_tasks:
        raise ValueError(f"task_id {task_id} out of range for {suite!r} ({bench.n_tasks} tasks)")
    task = bench.get_task(int(task_id))
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    if not os.path.isfile(bddl):
        raise FileNotFoundError(f"BDDL file of {suite}/{task_id} not found: {bddl}")
    # this distribution ships .npz init states; the benchmark loader reads both kinds
    init_states = np.asarray(bench.get_task_init_states(int(task_id)))
    return TaskSpec(suite, int(task_id), str(task.language), bddl, init_states)


class LiberoTask:
    """A LIBERO task env without camera observations (cameras are rendered on demand).

    Args:
        spec: the task.
        max_steps: control-step limit per episode.
        settle_steps: no-op steps after the init state (not recorded).
        fast_render: turn reflections off (about half the render time; changes pixels).
    """

    def __init__(self, spec: TaskSpec, *, max_steps: int = 400, settle_steps: int = 10, fast_render: bool = False):
        _setup_libero()
        from libero.libero.envs import OffScreenRenderEnv

        self.spec = spec
        self.max_steps = int(max_steps)
        self.settle_steps = int(settle_steps)
        # no camera observables: physics steps stay ~15 ms; hard_reset=False
        # keeps the compiled model between episodes (init states set everything)
        self.env = OffScreenRenderEnv(
            bddl_file_name=spec.bddl_file,
            camera_heights=64,
            camera_widths=64,
            use_camera_obs=False,
            hard_reset=False,
            horizon=self.max_steps + self.settle_steps + 10,
        )
        self.fast_render = fast_render

    def reset(self, init_index: int) -> dict:
        """Reset to init state ``init_index`` (mod the number of states) and settle."""
        self.env.reset()
        obs = self.env.set_init_state(self.spec.init_states[init_index % len(self.spec.init_states)])
        for _ in range(self.settle_steps):
            obs, _, _, _ = self.env.step(_NOOP)
        return obs

    def render(self, camera: str, size: int) -> np.ndarray:
        """``uint8 [size, size, 3]`` frame, rotated 180 degrees (LIBERO renders upside down)."""
        sim = self.env.env.sim
        if self.fast_render:
            import mujoco

            ctx = sim._render_context_offscreen
            if ctx is not None:
                ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        img = sim.render(camera_name=camera, width=size, height=size)
        return np.ascontiguousarray(img[::-1, ::-1])

    def close(self) -> None:
        self.env.close()


def eef_state(obs: dict) -> np.ndarray:
    """The 8-dim LeRobot LIBERO state from a robosuite observation dict.

    Examples:
        >>> obs = {"robot0_eef_pos": np.array([1.0, 2, 3]), "robot0_eef_quat": np.array([0.0, 0, 0, 1]),
        ...        "robot0_gripper_qpos": np.array([0.04, -0.04])}
        >>> eef_state(obs).tolist()
        [1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 0.03999999910593033, -0.03999999910593033]
    """
    import torch

    from nowwam.envs.state import quat_xyzw_to_axis_angle

    quat = torch.as_tensor(np.asarray(obs["robot0_eef_quat"], dtype=np.float64))
    aa = quat_xyzw_to_axis_angle(quat).numpy()
    return np.concatenate([obs["robot0_eef_pos"], aa, obs["robot0_gripper_qpos"]]).astype(np.float32)


def run_episode(
    task: LiberoTask,
    init_index: int,
    *,
    expert_config: ExpertConfig | None = None,
    record: bool = False,
    image_size: int = 128,
    frame_stride: int = 1,
) -> EpisodeResult:
    """Play the expert once from init state ``init_index``.

    Args:
        task: the task env.
        init_index: benchmark init state.
        expert_config: expert gains (its ``seed`` makes noisy rollouts replayable).
        record: keep every ``frame_stride``-th frame; the cameras are rendered
            after a successful episode from the saved physics states.
        image_size: camera side when recording.
        frame_stride: store every k-th control step.
    """
    rollout = _simulate(task, init_index, expert_config, record, frame_stride)
    images = _render_states(task, rollout.physics, image_size) if rollout.recorded else None
    return rollout.result(images)


@dataclass
class _Rollout:
    """An expert rollout before its cameras are rendered."""

    success: bool
    steps: int
    log: list[str]
    physics: list[np.ndarray]  # the flattened sim state of every stored step
    eef: list[np.ndarray]
    actions: list[np.ndarray]

    @property
    def recorded(self) -> bool:
        """A successful episode with stored steps: the one kind that is rendered and written."""
        return self.success and bool(self.actions)

    def result(self, images: dict[str, np.ndarray] | None) -> EpisodeResult:
        frames: dict[str, np.ndarray] = {}
        if self.recorded:
            frames = {**images, "state": np.stack(self.eef), "actions": np.stack(self.actions)}
        return EpisodeResult(self.success, self.steps, frames, self.log)


def _simulate(task: LiberoTask, init_index: int, expert_config: ExpertConfig | None, record: bool,
              frame_stride: int) -> _Rollout:
    if frame_stride < 1:
        raise ValueError(f"frame_stride must be >= 1, got {frame_stride}")
    obs = task.reset(init_index)
    expert = PickPlaceExpert(task.env, expert_config)
    expert.reset(obs)
    sim = task.env.env.sim
    states, eef, actions = [], [], []
    success = False
    steps = 0
    for t in range(task.max_steps):
        action = expert.act(obs)
        if expert.phase is Phase.FAILED:
            break
        if record and t % frame_stride == 0:
            # physics state only; frames are rendered afterwards, for successful episodes
            states.append(sim.get_state().flatten())
            eef.append(eef_state(obs))
            actions.append(action.astype(np.float32))
        obs, _, _, _ = task.env.step(action)
        steps = t + 1
        if task.env.check_success():
            success = True
            break
    return _Rollout(success, steps, list(expert.log), states, eef, actions)


def _render_states(task: LiberoTask, states: Sequence[np.ndarray], image_size: int) -> dict[str, np.ndarray]:
    """The camera frames of recorded physics states: ``{feature: uint8 [T, S, S, 3]}``."""
    sim = task.env.env.sim
    frames: dict[str, list[np.ndarray]] = {k: [] for k in CAMERAS}
    for flat in states:
        # the images of the recorded state: set it back and render (no stepping)
        sim.set_state_from_flattened(flat)
        sim.forward()
        for feature, camera in CAMERAS.items():
            frames[feature].append(task.render(camera, image_size))
    return {k: np.stack(v) for k, v in frames.items()}


def generate_demos(
    suite: str,
    task_ids: Sequence[int],
    episodes: int,
    out: str | os.PathLike,
    *,
    image_size: int = 128,
    frame_stride: int = 1,
    max_attempts: int | None = None,
    init_offset: int = 0,
    init_states: Sequence[int] | None = None,
    max_steps: int = 400,
    settle_steps: int = 10,
    video: bool = False,
    mode: str = "create",
    fps: float | None = None,
    fast_render: bool = False,
    noise: float = 0.0,
    seed: int = 0,
    expert: ExpertConfig | None = None,
    workers: int = 0,
    verbose: bool = True,
) -> GenerationReport:
    """Write ``episodes`` successful demonstrations per task into a LeRobot dataset.

    Args:
        suite: LIBERO suite (``libero_object``, ``libero_spatial``, ...).
        task_ids: task indices inside the suite.
        episodes: successful episodes wanted per task.
        out: dataset folder.
        image_size: side of both camera images.
        frame_stride: store every k-th control step.
        max_attempts: attempts per task (default ``2 * episodes + 3``); each uses
            the next init state.
        init_offset: first init state (attempts use ``init_offset``, ``init_offset + 1``, ...).
        init_states: the init states to attempt, in order (overrides
            ``init_offset``; ``max_attempts`` defaults to their number). Use
            :func:`tail_init_states` to keep the head of the 50 for evaluation.
        max_steps: control-step limit per attempt.
        settle_steps: no-op steps after the init state (not recorded).
        video: store cameras as MP4 instead of PNG-in-parquet.
        mode: :class:`~nowwam.data.LeRobotWriter` mode (``create`` / ``append`` / ``overwrite``).
        fps: ``info.json`` fps. Default: the real rate, ``20 / frame_stride``.
        fast_render: reflections off (faster; different pixels from the eval env).
        noise: std of position-command noise (diverse demonstrations).
        seed: base seed of the expert noise.
        expert: the expert's gains and clearances (default :class:`ExpertConfig`'s);
            ``noise`` and the per-attempt seed replace its own.
        workers: render processes (0: render in this process). Rendering is most of
            the cost; the physics still runs here, in attempt order, so the dataset is
            byte for byte the one of ``workers=0``: only the wall time changes.
        verbose: show the one line per attempt it logs (INFO), on stdout when the
            program configured no logging (:func:`nowwam.progress.shown`).

    Returns:
        The per-task report (also written to ``out/generation_report.json``).

    Raises:
        RuntimeError: a render process died (the message names the episode).
    """
    from nowwam.data.lerobot import LeRobotWriter

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if image_size < 8:
        raise ValueError(f"image_size must be >= 8, got {image_size}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers must be an int >= 0 (0: render in this process), got {workers!r}")
    if init_states is not None:
        init_states = [int(s) for s in init_states]
        if not init_states or any(s < 0 for s in init_states):
            raise ValueError(f"init_states must be a non-empty list of indices >= 0, got {init_states}")
        max_attempts = len(init_states) if max_attempts is None else min(int(max_attempts), len(init_states))
    max_attempts = 2 * episodes + 3 if max_attempts is None else int(max_attempts)
    fps = CONTROL_FREQ / frame_stride if fps is None else float(fps)
    out = Path(out)
    report = GenerationReport()
    report_path = out / "generation_report.json"
    if mode == "append" and report_path.exists():
        report.tasks = json.loads(report_path.read_text()).get("tasks", [])
    writer = LeRobotWriter(out, fps=fps, camera_features=list(CAMERAS), video=video, robot_type="panda", mode=mode)
    settings = dict(image_size=image_size, frame_stride=frame_stride, max_steps=max_steps, settle_steps=settle_steps,
                    noise=noise, fast_render=fast_render, fps=fps)
    # one line per attempt, logged; shown on stdout when verbose and the program configured no logging
    renderer = _RenderPool(workers) if workers else None
    try:
        with shown(_log, verbose):
            for task_id in task_ids:
                report.tasks = [t for t in report.tasks
                                if not (t["suite"] == suite and t["task_id"] == int(task_id) and mode != "append")]
                report.tasks.append(_record_task(suite, int(task_id), episodes, max_attempts, init_states, init_offset,
                                                 expert, noise, seed, settings, writer, renderer))
                out.mkdir(parents=True, exist_ok=True)
                report_path.write_text(json.dumps({"tasks": report.tasks}, indent=1))
            writer.close()
            _log.info("%s", report.summary())
    finally:
        if renderer is not None:
            renderer.close()
    return report


def _record_task(suite, task_id, episodes, max_attempts, init_states, init_offset, expert, noise, seed, settings,
                 writer, renderer) -> dict:
    """Attempt one task until ``episodes`` successes; write them in attempt order; return its report entry."""
    spec = task_spec(suite, task_id)
    image_size, frame_stride = settings["image_size"], settings["frame_stride"]
    task = LiberoTask(spec, max_steps=settings["max_steps"], settle_steps=settings["settle_steps"],
                      fast_render=settings["fast_render"])
    entry = {"suite": suite, "task_id": task_id, "instruction": spec.instruction, "attempts": 0,
             "successes": 0, "episode_indices": [], "init_states": [], "steps_per_episode": [],
             "settings": settings}
    pending: deque = deque()  # (init, rollout, frames future) of episodes being rendered elsewhere

    def write(init: int, rollout: _Rollout, images: dict[str, np.ndarray]) -> None:
        ep = writer.add_episode(rollout.result(images).frames, task=spec.instruction)
        entry["successes"] += 1
        entry["episode_indices"].append(ep)
        entry["init_states"].append(init % len(spec.init_states))
        entry["steps_per_episode"].append(rollout.steps)

    t0 = time.time()
    simulated = 0  # successes simulated (written or being rendered)
    try:
        for attempt in range(max_attempts):
            if simulated >= episodes:
                break
            init = init_states[attempt] if init_states is not None else init_offset + attempt
            cfg = replace(expert or ExpertConfig(), noise=noise, seed=seed + 1000 * task_id + init)
            entry["attempts"] += 1
            rollout = _simulate(task, init, cfg, True, frame_stride)
            _log.info("[%s %s] init %s: %s in %s steps (%s)", suite, task_id, init,
                      "ok" if rollout.success else "FAIL", rollout.steps, rollout.log[-1] if rollout.log else "")
            if not rollout.recorded:
                continue
            simulated += 1
            if renderer is None:
                write(init, rollout, _render_states(task, rollout.physics, image_size))
                continue
            # The physics stays here, in attempt order: an attempt's rollout depends (by ~1e-4) on the
            # episodes the same simulator ran before it, so simulating in the workers would make the
            # data depend on the worker count. Only the rendering, a pure function of a state, moves.
            pending.append((init, rollout, renderer.submit(spec, settings, rollout.physics, init)))
            while pending and (pending[0][2].done() or len(pending) > 2 * renderer.workers):
                init_, rollout_, frames = pending.popleft()
                write(init_, rollout_, frames.result())
        while pending:
            init_, rollout_, frames = pending.popleft()
            write(init_, rollout_, frames.result())
    finally:
        task.close()
    entry["seconds"] = round(time.time() - t0, 1)
    return entry


#: The task envs of this render process, built on first use.
_RENDER_TASKS: dict[tuple, LiberoTask] = {}


def _render_chunk(spec: TaskSpec, settings: dict, states: list[np.ndarray]) -> dict[str, np.ndarray]:
    key = (spec.suite, spec.task_id, settings["max_steps"], settings["settle_steps"], settings["fast_render"])
    if key not in _RENDER_TASKS:
        for old in _RENDER_TASKS.values():  # tasks come one after another: keep one env per process
            old.close()
        _RENDER_TASKS.clear()
        task = LiberoTask(spec, max_steps=settings["max_steps"], settle_steps=settings["settle_steps"],
                          fast_render=settings["fast_render"])
        # A freshly built env renders some states differently from one that has been reset (a flattened
        # state does not carry everything reset sets up); the recording env always has been.
        task.env.reset()
        _RENDER_TASKS[key] = task
    return _render_states(_RENDER_TASKS[key], states, settings["image_size"])


class _RenderedEpisode:
    """The frames of one episode, rendered in chunks by the pool's processes."""

    def __init__(self, futures: list, what: str):
        self.futures, self.what = futures, what

    def done(self) -> bool:
        return all(f.done() for f in self.futures)

    def result(self) -> dict[str, np.ndarray]:
        from concurrent.futures.process import BrokenProcessPool

        try:
            parts = [f.result() for f in self.futures]
        except BrokenProcessPool as e:
            raise RuntimeError(f"a render process died while rendering {self.what} (out of memory, or a crash in "
                               f"the simulator or its renderer); rerun with workers=0 to see the error in this "
                               f"process") from e
        return {k: np.concatenate([p[k] for p in parts]) for k in CAMERAS}


class _RenderPool:
    """``spawn``-ed processes that render recorded physics states (a forked MuJoCo/EGL context is unsafe)."""

    def __init__(self, workers: int, render=_render_chunk):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.workers = workers
        self._render = render
        self._pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))

    def submit(self, spec: TaskSpec, settings: dict, states: list[np.ndarray], init: int) -> _RenderedEpisode:
        chunks = [c for c in np.array_split(np.arange(len(states)), self.workers) if len(c)]
        futures = [self._pool.submit(self._render, spec, settings, [states[i] for i in c]) for c in chunks]
        return _RenderedEpisode(futures, f"{spec.suite} task {spec.task_id} init state {init}")

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


def _parser() -> argparse.ArgumentParser:
    from nowwam.eval.cli import int_at_least

    p = argparse.ArgumentParser(prog="python -m nowwam.demos.generate", description=__doc__.split("\n\n")[0])
    p.add_argument("--suite", required=True, help="libero_object, libero_spatial, ...")
    p.add_argument("--tasks", type=int, nargs="+", required=True, help="task indices inside the suite")
    p.add_argument("--episodes", type=int, default=5, help="successful episodes per task")
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--frame-stride", type=int, default=1, help="store every k-th control step")
    p.add_argument("--max-attempts", type=int, default=None)
    p.add_argument("--init-offset", type=int, default=0)
    p.add_argument("--init-states", type=int, nargs="+", default=None,
                   help="init states to attempt, in order (e.g. the tail 49 48 ... so evaluation keeps the head)")
    p.add_argument("--max-steps", type=int, default=400)
    p.add_argument("--settle-steps", type=int, default=10)
    p.add_argument("--video", action="store_true", help="store cameras as MP4")
    p.add_argument("--mode", choices=("create", "append", "overwrite"), default="create")
    p.add_argument("--fps", type=float, default=None)
    p.add_argument("--fast-render", action="store_true", help="reflections off (faster, different pixels)")
    p.add_argument("--noise", type=float, default=0.0, help="std of position-command noise")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int_at_least(0), default=0,
                   help="render processes (0: this process); the dataset is the same for any number")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point; returns 0 when every task got all its episodes."""
    args = _parser().parse_args(argv)
    report = generate_demos(
        args.suite, args.tasks, args.episodes, args.out, image_size=args.image_size, frame_stride=args.frame_stride,
        max_attempts=args.max_attempts, init_offset=args.init_offset, init_states=args.init_states, max_steps=args.max_steps,
        settle_steps=args.settle_steps, video=args.video, mode=args.mode, fps=args.fps,
        fast_render=args.fast_render, noise=args.noise, seed=args.seed, workers=args.workers,
    )
    return 0 if all(t["successes"] >= args.episodes for t in report.tasks) else 1


if __name__ == "__main__":
    sys.exit(main())
