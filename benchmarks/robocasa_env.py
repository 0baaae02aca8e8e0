"""Throughput of the RoboCasa GR1 env through the simulator bridge.

For each task: seconds to start the worker and build the task (``make``), to
reset, and steps/s of hold-pose steps (``--steps`` steps after one warm-up
step), with the ego camera alone and with the wrist camera added, at
``--size`` px. The simulator runs in the RoboCasa venv (``$NOWWAM_ROBOCASA_PYTHON``
or the cached one); the table says whether its assets were stand-ins.

Run: ``python benchmarks/robocasa_env.py --tasks PnPCupToDrawerClose --size 128 --steps 20``
(``--tasks all``: the 24 protocol tasks, about 5 minutes on 2 cores).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import format_table, machine  # noqa: E402


def measure(task: str, size: int, steps: int, wrist: bool, python: str | None = None) -> dict:
    from nowwam.envs.robocasa import make_robocasa_env

    start = time.perf_counter()
    env = make_robocasa_env(task, image_size=None, render_size=size, crop_size=None, wrist=wrist, python=python,
                            max_steps=steps + 10, seed=0)
    made = time.perf_counter() - start
    try:
        start = time.perf_counter()
        td = env.reset()
        reset = time.perf_counter() - start
        td["action"] = td["observation", "state"].clone()
        td = env.step(td)["next"]  # warm-up
        start = time.perf_counter()
        for _ in range(steps):
            td["action"] = td["observation", "state"].clone()
            td = env.step(td)["next"]
        rate = steps / (time.perf_counter() - start)
        return {"make_s": made, "reset_s": reset, "steps_per_s": rate, "stand_in": env.base_env.stand_in_assets}
    finally:
        env.close()


def run(tasks, size: int = 128, steps: int = 20, python: str | None = None) -> str:
    rows = []
    for task in tasks:
        for wrist in (False, True):
            m = measure(task, size, steps, wrist, python)
            rows.append([task, "ego + wrist" if wrist else "ego", size, round(m["make_s"], 1), round(m["reset_s"], 1),
                         round(m["steps_per_s"], 1), "yes" if m["stand_in"] else "no"])
    return format_table(["task", "cameras", "px", "make s", "reset s", "steps/s", "stand-in assets"], rows,
                        title=f"RoboCasa GR1 through the bridge ({machine()})")


def main(argv=None) -> int:
    from nowwam.envs.robocasa import ROBOCASA_TASKS

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["PnPCupToDrawerClose"], help="task names, or 'all'")
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--python", default=None, help="the RoboCasa interpreter")
    args = parser.parse_args(argv)
    tasks = list(ROBOCASA_TASKS) if args.tasks == ["all"] else args.tasks
    print(run(tasks, args.size, args.steps, args.python))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
