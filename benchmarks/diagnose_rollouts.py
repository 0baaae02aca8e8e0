"""Why does a LIBERO pick-and-place policy fail? Per-episode failure classes from logged rollouts.

Plays an exported policy folder (``NowWAMPolicy.from_pretrained``) on LIBERO init
states with chunk execution, logging every control step: the end-effector and
the goal object's positions, the gripper command, and whether the goal holds.
Each episode gets one class, decided from that log:

* ``success``: the goal predicate held before the step limit;
* ``went elsewhere``: the gripper never came within 10 cm of the object;
* ``stalled open``: it came near the object but never commanded the gripper closed;
* ``grasp missed``: it closed, but the object never rose 3 cm;
* ``dropped``: the object rose, then ended below that height outside the goal;
* ``held at timeout``: the object was still up in the gripper when time ran out.

It also reports the gripper command over time (first close, number of
open/close switches) and, with ``--probe``, how much the first action chunk
changes when the camera frames are blanked, taken from another init state,
or when the proprio state is another state's: a policy that ignores its
images moves the same way wherever the object is. Where this runs the
same observation pipeline as the evaluation (``LiberoTask`` renders the frames
the demonstrations were rendered with; the evaluation env gives the same pixels).

``--action-error DATASET ...`` measures the policy's open-loop error instead: the
mean squared difference between its chunk and the demonstration's next actions
(every ``--stride``-th frame of each episode of a scripted LeRobot dataset), so the
error on the demonstrations it trained on can be set beside the error on
demonstrations from init states it never saw.

::

    python benchmarks/diagnose_rollouts.py outputs/train_libero/policy --states 0-19 --out outputs/diag.json
    python benchmarks/diagnose_rollouts.py outputs/train_libero/policy --action-error TRAIN_DEMOS HELD_OUT_DEMOS
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from nowwam.keys import IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY  # noqa: E402

CLASSES = ("success", "went elsewhere", "stalled open", "grasp missed", "dropped", "held at timeout")


def parse_states(text: str) -> list[int]:
    """``"0-3,7"`` -> ``[0, 1, 2, 3, 7]``.

    Examples:
        >>> parse_states("0-3,7")
        [0, 1, 2, 3, 7]
    """
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def classify(log: dict, reach: float = 0.10, lift: float = 0.03) -> str:
    """The failure class of one logged episode (see the module docstring).

    Examples:
        >>> base = {"success": False, "obj_z": [0.1, 0.1], "dist": [0.3, 0.2], "grip": [-1, -1]}
        >>> classify(base)
        'went elsewhere'
        >>> classify(dict(base, dist=[0.3, 0.05]))
        'stalled open'
        >>> classify(dict(base, dist=[0.3, 0.02], grip=[-1, 1]))
        'grasp missed'
        >>> classify(dict(base, dist=[0.02, 0.02], grip=[1, 1], obj_z=[0.1, 0.2, 0.1]))
        'dropped'
        >>> classify(dict(base, dist=[0.02, 0.02], grip=[1, 1], obj_z=[0.1, 0.2, 0.2]))
        'held at timeout'
    """
    if log["success"]:
        return "success"
    if min(log["dist"]) > reach:
        return "went elsewhere"
    if max(log["grip"]) <= 0:
        return "stalled open"
    z = np.asarray(log["obj_z"])
    if (z - z[0]).max() < lift:
        return "grasp missed"
    return "held at timeout" if z[-1] - z[0] >= lift else "dropped"


def _observation(task, obs: dict, instruction: str, size: int) -> TensorDict:
    from nowwam.demos.generate import CAMERAS, eef_state

    frames = {k: torch.from_numpy(task.render(cam, size).copy()).permute(2, 0, 1) for k, cam in CAMERAS.items()}
    return TensorDict({IMAGE_KEY: frames["image"], WRIST_IMAGE_KEY: frames["wrist_image"],
                       STATE_KEY: torch.from_numpy(eef_state(obs)), "language_instruction": instruction}, [])


def _chunk(policy, td: TensorDict) -> torch.Tensor:
    with torch.no_grad():
        torch.manual_seed(0)
        return policy(td.clone())["vla_action", "chunk"].float()


def run_episode(policy, task, state: int, instruction: str, *, size: int, max_steps: int, execute: int,
                gripper_index: int = -1) -> dict:
    """Play one episode; returns its per-step log."""
    sim = task.env.env.sim
    obs = task.reset(state)
    body = _object_body_id(task)
    log = {"state": state, "success": False, "eef": [], "obj_z": [], "dist": [], "grip": [], "grip_raw": [],
           "steps": 0}
    t = 0
    while t < max_steps and not log["success"]:
        td = _observation(task, obs, instruction, size)
        chunk = _chunk(policy, td)[:execute]
        for action in chunk:
            a = action.numpy().astype(np.float64).copy()
            log["grip_raw"].append(round(float(a[gripper_index]), 3))
            a[gripper_index] = 1.0 if a[gripper_index] > 0 else -1.0  # the simulator's -1 open / +1 close
            obs, _, _, _ = task.env.step(a)
            eef, pos = np.asarray(obs["robot0_eef_pos"]), sim.data.body_xpos[body]
            log["eef"].append(eef.round(4).tolist())
            log["obj_z"].append(float(pos[2]))
            log["dist"].append(float(np.linalg.norm(eef - pos)))
            log["grip"].append(float(a[gripper_index]))
            t += 1
            if task.env.check_success():
                log["success"] = True
                break
            if t >= max_steps:
                break
    log["steps"] = t
    grip = np.asarray(log["grip"])
    closes = np.flatnonzero(grip > 0)
    log["first_close"] = int(closes[0]) if len(closes) else None
    log["gripper_switches"] = int((np.diff(np.sign(grip)) != 0).sum()) if len(grip) > 1 else 0
    log["min_dist"] = float(min(log["dist"]))
    log["max_lift"] = float(max(log["obj_z"]) - log["obj_z"][0])
    log["max_grip_raw"] = float(max(log["grip_raw"]))
    return log


def _object_body_id(task) -> int:
    """The simulator body id of the task's goal object (the one to pick)."""
    from nowwam.demos.scripted_expert import parse_pick_place_goal

    env = task.env.env
    goal = parse_pick_place_goal(env.parsed_problem["goal_state"])
    return int(env.obj_body_id[goal.obj])


def probe(policy, task, states: list[int], instruction: str, size: int) -> dict:
    """Mean |change| of the first chunk (position and rotation dims) under observation swaps."""
    obs = [_observation(task, task.reset(s), instruction, size) for s in states]
    base = [_chunk(policy, o)[:, :6] for o in obs]
    n = len(obs)
    out = {"across init states": [], "frames blanked": [], "frames of another state": [],
           "proprio of another state": []}
    for i in range(n):
        for j in range(i + 1, n):
            out["across init states"].append(float((base[i] - base[j]).abs().mean()))
        other = obs[(i + n // 2) % n]
        blank = obs[i].clone()
        blank[IMAGE_KEY].zero_()
        blank[WRIST_IMAGE_KEY].zero_()
        swap = obs[i].clone()
        swap[IMAGE_KEY], swap[WRIST_IMAGE_KEY] = other[IMAGE_KEY].clone(), other[WRIST_IMAGE_KEY].clone()
        prop = obs[i].clone()
        prop[STATE_KEY] = other[STATE_KEY].clone()
        for name, td in (("frames blanked", blank), ("frames of another state", swap), ("proprio of another state", prop)):
            out[name].append(float((_chunk(policy, td)[:, :6] - base[i]).abs().mean()))
    return {k: float(np.mean(v)) for k, v in out.items()}


def action_error(policy, dataset: str | Path, *, stride: int = 4, instruction: str | None = None) -> dict:
    """Open-loop error of ``policy`` on every episode of a LeRobot dataset of scripted demonstrations.

    Returns ``{"frames", "mse_position_rotation", "mse_gripper", "gripper_sign_agreement"}``: the mean squared
    error of the chunk's dims 0-5 and of the gripper dim against the demonstration's next actions (real
    steps only, no padding), and how often the gripper's sign matches.
    """
    import io

    import pyarrow.parquet as pq
    from PIL import Image

    root = Path(dataset)
    files = sorted(root.glob("data/*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root}: no data/*/*.parquet episodes (a LeRobot v2 dataset folder is expected)")
    tasks = [json.loads(line)["task"] for line in (root / "meta" / "tasks.jsonl").read_text().splitlines() if line]
    pr, gr, agree, frames = [], [], [], 0

    def image(cell):
        return torch.from_numpy(np.array(Image.open(io.BytesIO(cell["bytes"])).convert("RGB"))).permute(2, 0, 1)

    for f in files:
        table = pq.read_table(f)
        acts = np.asarray(table.column("actions").to_pylist(), dtype=np.float32)
        states = np.asarray(table.column("state").to_pylist(), dtype=np.float32)
        imgs, wrist = table.column("image").to_pylist(), table.column("wrist_image").to_pylist()
        text = instruction or tasks[int(table.column("task_index")[0].as_py())]
        for t in range(0, len(acts), stride):
            td = TensorDict({IMAGE_KEY: image(imgs[t]), WRIST_IMAGE_KEY: image(wrist[t]),
                             STATE_KEY: torch.from_numpy(states[t]), "language_instruction": text}, [])
            chunk = _chunk(policy, td).numpy()
            want = acts[t : t + len(chunk)]
            got = chunk[: len(want)]
            pr.append(((got[:, :6] - want[:, :6]) ** 2).mean())
            gr.append(((got[:, 6] - want[:, 6]) ** 2).mean())
            agree.append((np.sign(got[:, 6]) == np.sign(want[:, 6])).mean())
            frames += 1
    return {"frames": frames, "mse_position_rotation": float(np.mean(pr)), "mse_gripper": float(np.mean(gr)),
            "gripper_sign_agreement": float(np.mean(agree))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("policy", help="an exported policy folder (NowWAMPolicy.from_pretrained)")
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--task", type=int, default=0)
    p.add_argument("--states", default="0-19", help="init states, e.g. 0-19 or 41,45,49")
    p.add_argument("--max-steps", type=int, default=280)
    p.add_argument("--execute", type=int, default=12, help="chunk steps executed before replanning")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--probe", action="store_true", help="also measure the first chunk's dependence on the frames")
    p.add_argument("--action-error", nargs="+", metavar="DATASET",
                   help="instead of rollouts: the open-loop action error on these LeRobot demonstration folders")
    p.add_argument("--stride", type=int, default=4, help="with --action-error: every k-th frame")
    p.add_argument("--out", help="write the per-episode logs and the summary (JSON) here")
    args = p.parse_args(argv)

    from nowwam.policy_folder import NowWAMPolicy

    policy = NowWAMPolicy.from_pretrained(args.policy).eval()
    if args.action_error:
        errors = {d: action_error(policy, d, stride=args.stride) for d in args.action_error}
        for d, e in errors.items():
            print(f"{d}: {json.dumps(e)}")
        if args.out:
            Path(args.out).write_text(json.dumps({"policy": args.policy, "action_error": errors}, indent=1))
        return 0

    from nowwam.demos.generate import LiberoTask, task_spec

    spec = task_spec(args.suite, args.task)
    task = LiberoTask(spec, max_steps=args.max_steps, settle_steps=10, fast_render=True)
    states = parse_states(args.states)
    logs = []
    for s in states:
        log = run_episode(policy, task, s, spec.instruction, size=args.image_size, max_steps=args.max_steps,
                          execute=args.execute)
        log["class"] = classify(log)
        logs.append(log)
        print(f"state {s:2d}: {log['class']:15s} steps {log['steps']:3d}  min dist {log['min_dist']:.3f} m  "
              f"max lift {log['max_lift']:.3f} m  first close {log['first_close']}  switches {log['gripper_switches']}  "
              f"max raw gripper {log['max_grip_raw']:+.2f}",
              flush=True)
    counts = {c: sum(log["class"] == c for log in logs) for c in CLASSES}
    summary = {"policy": args.policy, "states": states, "execute": args.execute, "classes": counts}
    if args.probe:
        summary["probe"] = probe(policy, task, states[: min(6, len(states))], spec.instruction, args.image_size)
        print("first-chunk dependence:", json.dumps(summary["probe"]))
    print("classes:", json.dumps(counts))
    if args.out:
        Path(args.out).write_text(json.dumps({"summary": summary, "episodes": logs}))
    task.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
