"""A LIBERO-Plus task as a TorchRL env: the authors' rollout (or the perturbed robot kept), sensor noise, safe init states."""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nowwam.envs._libero_build import SimSource, build_libero_schema_env
from nowwam.envs._mujoco_gl import ensure_headless_gl
from nowwam.envs.liberoplus.assets import ASSETS_ENV_VAR, configure_liberoplus_assets, missing_assets
from nowwam.envs.liberoplus.tasks import TASK_STRINGS, LiberoPlusTask, _package_root, _resolve, task_instruction, verbatim_instruction
from nowwam.envs.paths import MissingAssetsError
from nowwam.envs.sim_hooks import RenderOptions, SimHook
from nowwam.safe_load import load_with_numpy_arrays

__all__ = ["ROLLOUTS", "KeepRobotInitQpos", "load_init_states", "make_liberoplus_env", "task_init_state"]

#: How a LIBERO-Plus episode starts (``rollout=`` of :func:`make_liberoplus_env`, recorded as
#: ``liberoplus_rollout`` in every episode record). Both load the stored init state the package's
#: ``Benchmark.get_task_init_states`` reads (the base task's; a layout task's own, under
#: ``init_files/libero_newobj``); they differ on robot-init tasks only.
ROLLOUTS = {
    # the authors' eval/libero.py: reset(), then set_init_state(stored state), which rewrites every
    # qpos, the robot's included: a robot-init task then starts from the base task's robot pose
    "stored_state": "reset, then the stored init state rewrites every joint (robot-init perturbation undone)",
    # ours: the same, then the robot class's perturbed init_qpos put back (what the category is meant to test)
    "perturbed_robot": "reset, the stored init state, then the robot-init task's perturbed init_qpos re-applied",
}


class KeepRobotInitQpos(SimHook):
    """Re-apply the robot's own ``init_qpos`` after the init state is loaded.

    LIBERO-Plus robot-init tasks perturb the robot class's ``init_qpos``, but
    the stored init state of the base task, set right after reset, overwrites
    every joint with the unperturbed pose.
    """

    def apply_state(self, env) -> None:
        robot = env.env.robots[0]
        sim = env.sim
        sim.data.qpos[robot._ref_joint_pos_indexes] = np.asarray(robot.init_qpos)
        sim.data.qvel[robot._ref_joint_vel_indexes] = 0.0
        sim.forward()
        self.params = {"init_qpos": [float(x) for x in robot.init_qpos]}


def _noise_postprocess(raw_env):
    """Apply LIBERO-Plus's own sensor noise (agent view only) to an observation dict.

    LIBERO-Plus applies it in ``reset``/``step`` but not in ``set_init_state``,
    so the first frame after the init state would be clean without this.

    Args:
        raw_env: the LIBERO-Plus ``OffScreenRenderEnv`` (its ``noise`` level is read at every frame).
    """
    from liberoplus.liberoplus.envs import env_wrapper as ew
    from PIL import Image

    functions = (ew.motion_blur, ew.gaussian_blur, ew.zoom_blur, ew.fog, ew.glass_blur)

    def apply(obs):
        noise = int(getattr(raw_env, "noise", 0))
        if noise == 0 or "agentview_image" not in obs:
            return obs
        image = obs["agentview_image"]
        if image.dtype != np.uint8:
            image = (image * 255).astype(np.uint8)
        out = functions[(noise - 1) // 10](Image.fromarray(image), severity=(noise - 1) % 10 + 1)
        obs["agentview_image"] = np.asarray(out).astype(np.uint8)
        return obs

    return apply


def load_init_states(path: str | os.PathLike) -> np.ndarray:
    """A ``.pruned_init`` file (a pickled numpy array) without running arbitrary pickled code.

    ``torch.load(weights_only=True)`` with exactly the numpy types such a file
    holds allow-listed (:func:`nowwam.safe_load.load_with_numpy_arrays`);
    anything else in the file is refused.
    """
    return np.asarray(load_with_numpy_arrays(path))


def task_init_state(task: LiberoPlusTask, init_state_id: int = 0) -> tuple[np.ndarray, Path]:
    """``(states [1, D], file)``: the stored init state a task starts from, as LIBERO-Plus's benchmark reads it.

    Layout tasks (``*_add_*``, ``*_level*``) have one stored state each, with
    their added or moved objects, under ``init_files/libero_newobj/<suite>/``
    (``Benchmark.get_task_init_states`` reshapes it to one row); every other
    category uses its base task's states under ``init_files/<suite>/``.

    Examples:
        >>> from nowwam.envs.liberoplus.tasks import _resolve
        >>> states, path = task_init_state(_resolve("libero_goal", "open_the_middle_drawer_of_the_cabinet_add_1"))  # doctest: +SKIP
        >>> states.shape[0], path.parent.parent.name  # doctest: +SKIP
        (1, 'libero_newobj')
    """
    root = _package_root() / "init_files"
    if task.category == "layout":
        path = root / "libero_newobj" / task.suite / f"{task.name}.pruned_init"
        states = load_init_states(path).reshape(1, -1)
    else:
        path = root / task.suite / f"{task.base}.pruned_init"
        states = load_init_states(path)
    if not 0 <= int(init_state_id) < len(states):
        raise ValueError(f"{task.name}: init_state_id {init_state_id} out of range ({len(states)} init states in {path})")
    return np.asarray(states)[int(init_state_id) : int(init_state_id) + 1], path


def make_liberoplus_env(
    suite: str,
    task: str | int | LiberoPlusTask,
    *,
    image_size: int | None = 224,
    render_size: int = 256,
    wrist: bool = True,
    side_by_side: bool = False,
    settle_steps: int = 10,
    max_steps: str | int = "standard",
    init_state_id: int = 0,
    seed: int | None = None,
    render: RenderOptions | None = None,
    sim_hooks: Sequence[SimHook] = (),
    pixel_transforms: Sequence = (),
    transforms: Sequence = (),
    assets: str | os.PathLike | None = None,
    check_assets: bool = True,
    env_kwargs: dict | None = None,
    device=None,
    task_string: str = "stripped",
    rollout: str = "stored_state",
    stand_in_assets: bool = False,
    stand_in_cache: str | os.PathLike | None = None,
    read_every: int | None = None,
    chunked: bool = False,
):
    """Build one LIBERO-Plus task with the same observation pipeline as :func:`~nowwam.envs.make_libero_env`.

    Args:
        suite: LIBERO suite of the task.
        task: task name, index in the suite's list, or a :class:`LiberoPlusTask`.
        init_state_id: which stored init state to use (the protocol runs one
            trial per task, state 0; layout tasks store exactly one, see
            :func:`task_init_state`).
        check_assets: check asset files first and raise
            :class:`~nowwam.envs.paths.MissingAssetsError` naming them.
        task_string: ``"stripped"`` (:func:`task_instruction`, file-name suffix
            removed) or ``"verbatim"`` (:func:`verbatim_instruction`, as the
            authors passed it).
        rollout: how an episode starts, one of :data:`ROLLOUTS`: ``"stored_state"``
            (the stored init state rewrites every joint, so robot-init tasks
            start from the base robot pose, as in the authors' rollout) or
            ``"perturbed_robot"`` (robot-init tasks keep their perturbed pose).
        stand_in_assets: when the asset tree lacks files of this task, build
            it on flagged stand-ins instead of failing
            (:func:`~nowwam.envs.liberoplus.stand_ins.stand_in_asset_root`, in
            ``stand_in_cache``); the episode records ``stand_in_assets: true``
            and the files, and reports mark it NOT comparable. Real files win.
        read_every: render only the observations read every ``read_every`` policy steps (off for
            noise tasks, whose sensor noise needs every frame); see :func:`~nowwam.envs.make_libero_env`.
        chunked: ready for a chunk-executing policy, as in :func:`~nowwam.envs.make_libero_env`.
        Other args: as in :func:`~nowwam.envs.make_libero_env`; both build through one path
        (:func:`nowwam.envs._libero_build.build_libero_schema_env`).
    """
    if rollout not in ROLLOUTS:
        raise ValueError(f"rollout must be one of {sorted(ROLLOUTS)}, got {rollout!r}")
    if task_string not in TASK_STRINGS:
        raise ValueError(f"task_string must be {' or '.join(map(repr, TASK_STRINGS))}, got {task_string!r}")
    ensure_headless_gl()
    task = _resolve(suite, task)
    if task.category == "noise" and task.params["noise_type"] in ("fog", "glass_blur") and render_size != 256:
        raise ValueError(
            f"{task.name}: LIBERO-Plus {task.params['noise_type']} is written for 256x256 frames; "
            f"use render_size=256 (got {render_size}) and let image_size resize"
        )
    stand_ins: list[str] = []
    if stand_in_assets:
        from nowwam.envs.liberoplus.stand_ins import stand_in_asset_root, stand_in_files

        stand_ins = stand_in_files(task, assets)  # what the real tree lacks
        if stand_ins:
            assets = stand_in_asset_root([task], assets, stand_in_cache)
    root = configure_liberoplus_assets(assets)
    setting = f"make_liberoplus_env(assets=...) / ${ASSETS_ENV_VAR}"
    if check_assets:
        missing = missing_assets(task, root)
        if missing:
            raise MissingAssetsError(missing, str(root), setting)
    init_states, init_file = task_init_state(task, init_state_id)

    def make_raw(size: int, kwargs: dict):
        from liberoplus.liberoplus.envs import OffScreenRenderEnv

        return OffScreenRenderEnv(bddl_file_name=str(task.bddl_file), camera_heights=size, camera_widths=size,
                                  **kwargs)

    fields = {"liberoplus_rollout": rollout, "init_state_file": str(init_file.relative_to(_package_root())),
              "stand_in_assets": bool(stand_ins), **({"stand_in_files": stand_ins} if stand_ins else {})}
    source = SimSource(
        make_raw=make_raw,
        instruction=task_instruction(task) if task_string == "stripped" else verbatim_instruction(task),
        init_states=init_states, init_state_mode="fixed", init_state_id=0,
        assets_root=lambda: str(root), assets_setting=setting,
        hooks=[KeepRobotInitQpos()] if task.category == "robot" and rollout == "perturbed_robot" else [],
        obs_postprocess=_noise_postprocess if task.category == "noise" else None,  # made for the built raw env
        # copied into every episode record by the runner
        attributes={"liberoplus_task": task, "episode_record_fields": lambda: dict(fields)},
    )
    return build_libero_schema_env(
        source, suite=suite, image_size=image_size, render_size=render_size, wrist=wrist, side_by_side=side_by_side,
        settle_steps=settle_steps, max_steps=max_steps, seed=seed, render=render, sim_hooks=sim_hooks,
        pixel_transforms=pixel_transforms, transforms=transforms, env_kwargs=env_kwargs, device=device,
        read_every=read_every, chunked=chunked,
    )
