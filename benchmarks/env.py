"""Simulator throughput of the LIBERO env: camera size, render options, render-only-when-read, workers.

Two cameras (agent view + wrist) rendered at ``--sizes`` px (the policy's
images equal the render size here), stepped with random actions. Each
setting is timed in blocks of ``--execute`` steps (one replanning period of
a chunked policy, so a render-only-when-read block renders exactly once);
steps/s is ``execute`` over the median block time after one warm-up block.

Tables:

1. steps/s per size for every combination of render options (reflections and
   shadows on / off) and render-only-when-read (off: every step renders; on:
   one step in ``execute``), and the projected 280-step episode (a
   ``libero_object`` episode at the standard limit) with its speed-up;
2. 1 vs 2 worker processes (aggregate steps/s, each worker its own env);
3. the projected wall time of the full LIBERO-Plus protocol per worker
   (every episode run to its step limit: an upper bound; env time only, the
   policy's time comes on top);
4. the step against its physics floor (:func:`floor_table`): CPU time per step of
   ``make_libero_env("libero_object", 0, image_size=64, render_size=64, read_every=12)`` over 96
   zero-action steps, against the bare LIBERO ``ControlEnv`` with no renderer (physics only), the
   two stepped side by side in one process (alternating blocks of ``read_every`` steps, so that load
   from other processes hits both alike), and the library's step split into its camera renders
   (measured inside the frame gate) and the rest.

Run: ``python benchmarks/env.py --sizes 64 128 224 256 --blocks 3``; the floor table alone:
``python benchmarks/env.py --floor-only --floor-repeats 5``.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import format_table, machine  # noqa: E402

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

EPISODE_STEPS = 280
SETTLE_STEPS = 10


def _make_env(size: int, fast_render: bool, suite="libero_object", task_id=0):
    from nowwam.envs import RenderOptions, make_libero_env

    render = RenderOptions(reflections=False, shadows=False) if fast_render else None
    return make_libero_env(suite, task_id, image_size=None, render_size=size, settle_steps=SETTLE_STEPS,
                           max_steps=10_000, seed=0, render=render)


def _time_blocks(env, read_every: int | None, execute: int, blocks: int) -> tuple[float, float, float]:
    """Median wall seconds and median CPU seconds (all threads) per block of ``execute`` steps after one
    warm-up block, and the wall seconds of the reset."""
    import torch

    from nowwam.envs.frame_gate import schedule_frame_reads

    schedule_frame_reads(env, read_every)
    generator = torch.Generator().manual_seed(0)
    low, high = env.action_spec.space.low, env.action_spec.space.high
    start = time.perf_counter()
    td = env.reset()
    reset_s = time.perf_counter() - start
    times, cpu = [], []
    for block in range(blocks + 1):
        start, start_cpu = time.perf_counter(), time.process_time()
        for _ in range(execute):
            action = low + (high - low) * torch.rand(low.shape, generator=generator)
            action[-1] = -1.0
            td["action"] = action * 0.3
            td = env.step(td)["next"]
        if block:  # block 0 is the warm-up
            times.append(time.perf_counter() - start)
            cpu.append(time.process_time() - start_cpu)
    return statistics.median(times), statistics.median(cpu), reset_s


def size_table(sizes, execute, blocks, render_options=(False, True)) -> tuple[str, dict[str, float]]:
    rows, rates = [], {}
    for size in sizes:
        for fast in render_options:
            env = _make_env(size, fast)
            try:
                results = {}
                for on_read in (False, True):
                    block, cpu, reset_s = _time_blocks(env, execute if on_read else None, execute, blocks)
                    results[on_read] = (block / execute, cpu / execute, reset_s)
            finally:
                env.close()
            episode = {k: reset_s + EPISODE_STEPS * step for k, (step, _, reset_s) in results.items()}
            episode_cpu = {k: EPISODE_STEPS * cpu for k, (_, cpu, _) in results.items()}
            for on_read in (False, True):
                step, cpu, _ = results[on_read]
                rates[f"{size} px, {'fast render' if fast else 'default render'}, read-only render "
                      f"{'on' if on_read else 'off'}"] = 1 / step
                rows.append([size, "off" if fast else "on", "on" if on_read else "off", round(1 / step, 1),
                             round(cpu * 1e3, 1), round(episode[on_read], 1), f"{episode[False] / episode[on_read]:.2f}x",
                             f"{episode_cpu[False] / episode_cpu[on_read]:.2f}x"])
    return format_table(["px", "reflections+shadows", "render only when read", "steps/s (wall)", "CPU ms/step",
                         "280-step episode s (wall)", "episode speed-up (wall)", "episode speed-up (CPU)"], rows,
                        f"env steps/s, two cameras, libero_object task 0 (read every {execute} steps; "
                        f"median of {blocks} blocks of {execute} steps after 1 warm-up block)"), rates


def episode_table(sizes, steps: int, execute: int = 12) -> str:
    """Whole episodes through the harness (:class:`~nowwam.eval.runner.EpisodeRunner`), render every step vs only when read."""
    from nowwam.eval import EvalTask, RandomChunkPolicy
    from nowwam.eval.runner import EpisodeRunner

    rows = []
    for size in sizes:
        times = {}
        for every_step in (True, False):
            options = {"max_steps": steps, "image_size": size, "render_size": size, "settle_steps": SETTLE_STEPS}
            runner = EpisodeRunner(RandomChunkPolicy(scale=0.3), env_options=options, execute=execute,
                                   render_every_step=every_step)
            try:
                runner._get_env(EvalTask("libero_object", 0, episode=1, seed=1))  # build the env before timing
                start_cpu = time.process_time()
                record = runner.run(EvalTask("libero_object", 0, episode=1, seed=1))  # same env, next init state
                cpu = time.process_time() - start_cpu
            finally:
                runner.close()
            if record["error"]:
                raise RuntimeError(record["error"])
            times[every_step] = (record["time_s"], cpu, record["steps"])
        (wall_a, cpu_a, n), (wall_b, cpu_b, _) = times[True], times[False]
        rows.append([size, n, round(wall_a, 1), round(wall_b, 1), f"{wall_a / wall_b:.2f}x", round(cpu_a, 1),
                     round(cpu_b, 1), f"{cpu_a / cpu_b:.2f}x"])
    return format_table(["px", "steps", "every step s (wall)", "only when read s (wall)", "speed-up (wall)",
                         "every step CPU s", "only when read CPU s", "speed-up (CPU)"], rows,
                        f"one episode through the harness, libero_object task 0, random chunks, execute {execute} "
                        f"(env + harness; the env is built before timing)")


def _worker(size, execute, blocks, on_read, barrier, queue):
    import torch

    torch.set_num_threads(1)
    env = _make_env(size, False)
    barrier.wait()
    start = time.perf_counter()
    block, _, _ = _time_blocks(env, execute if on_read else None, execute, blocks)
    queue.put((execute / block, time.perf_counter() - start))
    env.close()


def workers_table(size, execute, blocks, counts=(1, 2), on_read=True) -> str:
    ctx = mp.get_context("spawn")
    rows = []
    for n in counts:
        barrier, queue = ctx.Barrier(n), ctx.Queue()
        procs = [ctx.Process(target=_worker, args=(size, execute, blocks, on_read, barrier, queue)) for _ in range(n)]
        for p in procs:
            p.start()
        rates = [queue.get()[0] for _ in procs]
        for p in procs:
            p.join()
        rows.append([n, round(sum(rates), 1), round(statistics.mean(rates), 1)])
    return format_table(["workers", "aggregate steps/s", "steps/s per worker"], rows,
                        f"worker processes ({size} px, render only when read {'on' if on_read else 'off'}, "
                        f"{os.cpu_count()} cores visible)")


def protocol_table(steps_per_s: dict[str, float]) -> str:
    """Projected LIBERO-Plus protocol time per worker at the measured steps/s."""
    from nowwam.envs.libero import step_limit
    from nowwam.envs.liberoplus import liberoplus_protocol

    tasks = liberoplus_protocol()
    steps = sum(step_limit(t.suite) + SETTLE_STEPS for t in tasks)
    rows = [[name, len(tasks), steps, round(rate, 1), round(steps / rate / 3600, 1)] for name, rate in steps_per_s.items()]
    return format_table(["setting", "episodes", "env steps (all to the limit)", "steps/s", "hours per worker"], rows,
                        "projected LIBERO-Plus protocol wall time per worker (env only; upper bound)")


#: the two cameras every LIBERO policy reads (agent view and wrist), as robosuite names them
CAMERAS = ("agentview", "robot0_eye_in_hand")


def _bare_control_env(suite: str, task_id: int, renderer: bool = False):
    """LIBERO's own ``ControlEnv`` of the task with no camera observations: the physics floor.

    With ``renderer`` it has an offscreen renderer (never used by its steps), so that the same camera
    renders as the library's can be timed on it alone: :func:`_bare_renders`.
    """
    from libero.libero import benchmark
    from libero.libero.envs.env_wrapper import ControlEnv

    bddl = benchmark.get_benchmark_dict()[suite]().get_task_bddl_file_path(task_id)
    return ControlEnv(bddl_file_name=bddl, use_camera_obs=False, has_offscreen_renderer=renderer, horizon=10_000)


def _bare_renders(bare, size: int) -> float:
    """CPU seconds of one read's renders straight from the simulator: both cameras at ``size`` px."""
    start = time.process_time()
    for camera in CAMERAS:
        bare.env.sim.render(width=size, height=size, camera_name=camera)
    return time.process_time() - start


def _bare_reset(bare, init_state) -> None:
    """The library's reset sequence on the bare env: reset, init state, settle steps (gripper open)."""
    import numpy as np

    bare.reset()
    bare.set_init_state(init_state)
    settle = np.zeros(7)
    settle[-1] = -1.0
    for _ in range(SETTLE_STEPS):
        bare.step(settle)


def floor_table(repeats: int = 3, steps: int = 96, read_every: int = 12, image_size: int = 64,
                suite: str = "libero_object", task_id: int = 0) -> tuple[str, list[dict[str, float]]]:
    """CPU ms per step of the library's env against the bare ``ControlEnv``, side by side.

    Each repeat resets both envs to init state 0 (10 settle steps), then steps them ``steps``
    zero-action steps in alternating blocks of ``read_every`` steps; the library env renders its two
    cameras once per block (at the read, :mod:`nowwam.envs.frame_gate`). The bare env's steps render
    nothing (the physics floor); after each of its blocks the same two cameras are rendered at the
    same size straight from its ``MjSim`` (the renders' floor), timed apart. CPU time is the
    process's (``time.process_time``: the GL driver's threads count too).

    Returns:
        The table and, per repeat, ``{"library", "renders", "bare", "bare_renders"}`` in ms per step.
    """
    import numpy as np
    import torch

    from nowwam.envs import make_libero_env

    if steps % read_every:
        raise ValueError(f"steps ({steps}) must be a multiple of read_every ({read_every})")
    library = make_libero_env(suite, task_id, image_size=image_size, render_size=image_size,
                              settle_steps=SETTLE_STEPS, max_steps=steps + 1, init_state_mode="fixed",
                              seed=0, read_every=read_every)
    bare = _bare_control_env(suite, task_id, renderer=True)
    init_state = library.base_env.init_states[0]
    gate = library.base_env.sim_env.frames
    zero, zero_np = torch.zeros(library.action_spec.shape), np.zeros(7)
    results = []
    try:
        for _ in range(repeats):
            td = library.reset()
            _bare_reset(bare, init_state)
            cpu = {"library": 0.0, "bare": 0.0, "bare_renders": 0.0}
            render_before = gate.render_cpu_s
            for _ in range(steps // read_every):
                start = time.process_time()
                for _ in range(read_every):
                    td["action"] = zero
                    td = library.step(td)["next"]
                cpu["library"] += time.process_time() - start
                start = time.process_time()
                for _ in range(read_every):
                    bare.step(zero_np)
                cpu["bare"] += time.process_time() - start
                cpu["bare_renders"] += _bare_renders(bare, image_size)
            results.append({"library": cpu["library"] / steps * 1e3, "bare": cpu["bare"] / steps * 1e3,
                            "renders": (gate.render_cpu_s - render_before) / steps * 1e3,
                            "bare_renders": cpu["bare_renders"] / steps * 1e3})
    finally:
        library.close()
        bare.close()
    rows = []
    for i, r in enumerate(results):
        rest = r["library"] - r["renders"]
        floor = r["bare"] + r["bare_renders"]
        rows.append([i + 1, f"{r['library']:.2f}", f"{r['renders']:.2f}", f"{rest:.2f}", f"{r['bare']:.2f}",
                     f"{r['bare_renders']:.2f}", f"{r['library'] / r['bare']:.2f}x", f"{rest / r['bare']:.2f}x",
                     f"{r['library'] / floor:.2f}x"])

    def spread(values):
        return f"{statistics.median(values):.2f}x (range {min(values):.2f}-{max(values):.2f})"

    title = (f"env step vs physics floor, CPU ms per step: {suite} task {task_id}, {image_size} px (rendered at "
             f"{image_size}), two cameras read every {read_every} steps, {steps} zero-action steps per repeat; "
             f"bare = LIBERO ControlEnv stepping with no camera, bare renders = the same two cameras rendered "
             f"straight from its MjSim once per {read_every} steps. Ratio to physics "
             f"{spread([r['library'] / r['bare'] for r in results])}, without the renders "
             f"{spread([(r['library'] - r['renders']) / r['bare'] for r in results])}; to physics + bare renders "
             f"{spread([r['library'] / (r['bare'] + r['bare_renders']) for r in results])}")
    return format_table(["repeat", "library ms/step", "of which renders", "library without renders", "bare ms/step",
                         "bare renders ms/step", "ratio", "ratio without renders", "ratio to physics + renders"],
                        rows, title), results


def run(sizes=(64, 224), execute=12, blocks=2, workers=True, protocol=True, render_options=(False, True),
        episode_sizes=(), episode_steps=280, floor_repeats=0) -> str:
    table, rates = size_table(sizes, execute, blocks, render_options) if sizes else ("", {})
    out = [f"env benchmark; machine: {machine()}", *([table] if table else [])]
    if floor_repeats:
        out.append(floor_table(floor_repeats, read_every=execute)[0])
    if episode_sizes:
        out.append(episode_table(episode_sizes, episode_steps, execute))
    if workers and sizes:
        out.append(workers_table(min(sizes), execute, blocks))
    if protocol and rates:
        out.append(protocol_table(rates))
    return "\n\n".join(out)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 128, 224, 256])
    p.add_argument("--execute", type=int, default=12, help="policy replanning period (NowWAM: 12)")
    p.add_argument("--blocks", type=int, default=3)
    p.add_argument("--no-workers", action="store_true")
    p.add_argument("--no-protocol", action="store_true")
    p.add_argument("--default-render-only", action="store_true", help="skip the reflections/shadows-off rows")
    p.add_argument("--episode-sizes", type=int, nargs="*", default=[], help="also time whole episodes at these px")
    p.add_argument("--episode-steps", type=int, default=280)
    p.add_argument("--floor-repeats", type=int, default=3,
                   help="repeats of the step-vs-physics-floor table (96 steps each; 0: skip it)")
    p.add_argument("--floor-only", action="store_true", help="print only the step-vs-physics-floor table")
    args = p.parse_args(argv)
    if args.floor_repeats < 0 or (args.floor_only and args.floor_repeats == 0):
        p.error(f"--floor-repeats must be >= 1 with --floor-only and >= 0 otherwise, got {args.floor_repeats}")
    sizes = [] if args.floor_only else args.sizes
    print(run(sizes, args.execute, args.blocks, workers=not args.no_workers, protocol=not args.no_protocol,
              render_options=(False,) if args.default_render_only else (False, True),
              episode_sizes=[] if args.floor_only else args.episode_sizes, episode_steps=args.episode_steps,
              floor_repeats=args.floor_repeats))


if __name__ == "__main__":
    main()
