"""LIBERO tasks as TorchRL environments with the NowWAM observation pipeline.

Built on :class:`torchrl.envs.LiberoEnv`. The observation pipeline matches the
LeRobot LIBERO datasets the policy is trained on:

* ``("observation", "image")`` / ``("observation", "wrist_image")``: agent-view
  and wrist cameras, rendered at ``render_size`` (LIBERO's 256 by default),
  rotated 180 degrees (LIBERO renders upside down), resized to ``image_size``;
  ``uint8 [3, H, W]``;
* ``("observation", "state")``: 8 dims, eef position (3) + axis-angle (3) +
  gripper qpos (2);
* ``language_instruction`` at the root, ``success`` / ``done`` flags.

After every reset the init state is set and ``settle_steps`` no-op actions
(zero delta, gripper -1) let objects come to rest (10 in the common harnesses,
30 in NowWAM's).
"""
from __future__ import annotations

import os
from collections.abc import Sequence

from torchrl.envs import TransformedEnv
from torchrl.envs.libs.libero import LiberoEnv
from torchrl.envs.transforms import Transform

from nowwam.envs._libero_build import CheckedActionShape, SimSource, build_libero_schema_env
from nowwam.envs._libero_build import wrap_observation_pipeline  # noqa: F401  (its old home; callers import it from here)
from nowwam.envs._mujoco_gl import ensure_headless_gl
from nowwam.envs.paths import ASSETS_ENV_VAR, configure_libero_paths
from nowwam.envs.sim_hooks import HookedSimEnv, RenderOptions, SimHook
from nowwam.envs.step_limits import RENAMED_STEP_LIMITS, STEP_LIMIT_NAMES, STEP_LIMITS, step_limit

__all__ = [
    "LIBERO_SUITES",
    "RENAMED_STEP_LIMITS",
    "STEP_LIMITS",
    "STEP_LIMIT_NAMES",
    "HookedLiberoEnv",
    "make_libero_env",
    "libero_task_count",
    "step_limit",
]

LIBERO_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")


def _apply_asset_setting(assets: str | os.PathLike | None) -> None:
    assets = assets if assets is not None else os.environ.get(ASSETS_ENV_VAR)
    if assets is not None:
        configure_libero_paths(assets=assets)


def libero_task_count(suite: str) -> int:
    """Number of tasks in a LIBERO suite (10, or 90 for ``libero_90``).

    Examples:
        >>> libero_task_count("libero_spatial")  # doctest: +SKIP
        10
    """
    from torchrl.envs.libs.libero import _ensure_libero_config

    _ensure_libero_config()
    from libero.libero import benchmark

    suites = benchmark.get_benchmark_dict()
    if suite not in suites:
        raise ValueError(f"unknown LIBERO suite {suite!r}; available: {sorted(suites)}")
    return suites[suite]().n_tasks


class HookedLiberoEnv(CheckedActionShape, LiberoEnv):
    """:class:`~torchrl.envs.LiberoEnv` whose simulator runs through :class:`HookedSimEnv`.

    :func:`make_libero_env` builds the same env through the shared LIBERO-schema path
    (:mod:`nowwam.envs._libero_build`); this class is for building one by suite and task id directly.

    Keyword Args:
        sim_hooks (sequence of SimHook): render options / simulator perturbations.
        hook_seed (int, optional): seed of the hooks' parameter generator
            (also reset by :meth:`set_seed`).
        **kwargs: forwarded to :class:`~torchrl.envs.LiberoEnv`.
    """

    def __init__(
        self,
        task_suite=None,
        task_id=None,
        *,
        sim_hooks: Sequence[SimHook] = (),
        hook_seed: int | None = None,
        bddl_file: str | os.PathLike | None = None,
        **kwargs,
    ):
        self._sim_hooks = list(sim_hooks)
        self._hook_seed = hook_seed
        self._bddl_override = None if bddl_file is None else str(bddl_file)
        super().__init__(task_suite, task_id, **kwargs)

    def _build_env(self, task_suite, task_id, camera_height, camera_width, env_kwargs):  # type: ignore[override]
        if self._bddl_override is None:
            env = super()._build_env(task_suite, task_id, camera_height, camera_width, env_kwargs)
        else:
            # a rewritten task (e.g. with distractors): same task metadata, another BDDL file
            from libero.libero import benchmark
            from libero.libero.envs import OffScreenRenderEnv

            task = benchmark.get_benchmark_dict()[task_suite]().get_task(task_id)
            env = OffScreenRenderEnv(
                bddl_file_name=self._bddl_override, camera_heights=camera_height, camera_widths=camera_width, **env_kwargs
            )
            if self.instruction is None:
                self.instruction = str(task.language)
            self.task_suite, self.task_id = task_suite, task_id
        return HookedSimEnv(env, self._sim_hooks, seed=self._hook_seed)

    @property
    def sim_env(self) -> HookedSimEnv:
        """The hooked LIBERO ``ControlEnv`` (``.inner`` is the raw one)."""
        return self._env


def make_libero_env(
    suite: str,
    task_id: int,
    *,
    image_size: int | None = 224,
    render_size: int = 256,
    wrist: bool = True,
    side_by_side: bool = False,
    settle_steps: int = 10,
    max_steps: str | int = "standard",
    init_state_mode: str = "cycle",
    init_state_id: int = 0,
    seed: int | None = None,
    render: RenderOptions | None = None,
    sim_hooks: Sequence[SimHook] = (),
    pixel_transforms: Sequence[Transform] = (),
    transforms: Sequence[Transform] = (),
    assets: str | os.PathLike | None = None,
    distractors=None,
    env_kwargs: dict | None = None,
    device=None,
    read_every: int | None = None,
    chunked: bool = False,
) -> TransformedEnv:
    """Build one LIBERO task as a :class:`~torchrl.envs.TransformedEnv`.

    Args:
        suite: ``libero_spatial``, ``libero_object``, ``libero_goal``,
            ``libero_10`` or ``libero_90``.
        task_id: task index inside the suite.
        image_size: side of the images the policy gets (``None``: keep
            ``render_size``).
        render_size: side of the rendered frames. 256 matches LIBERO and the
            LeRobot datasets; rendering directly at ``image_size`` is faster.
        wrist: also render the wrist camera (``robot0_eye_in_hand``).
        side_by_side: also write ``("observation", "image_pair")`` =
            ``[image | wrist_image]`` along width.
        settle_steps: no-op steps after the init state (10 standard, 30 in the long protocol).
        max_steps: ``"standard"`` (220/280/300/520), ``"long"`` (400, 700
            for ``libero_10``) or an int (:data:`STEP_LIMITS`).
        init_state_mode: ``"cycle"`` (init state ``k`` on the k-th reset),
            ``"fixed"`` (always ``init_state_id``) or ``"random"``.
        init_state_id: the init state used by ``"fixed"``; with ``"cycle"`` the
            cycle starts there.
        seed: env seed (controller noise, random init states, hook parameters).
        render: :class:`RenderOptions` (reflections / shadows off for speed).
        sim_hooks: simulator perturbations (see :mod:`nowwam.envs.perturbations`).
        pixel_transforms: transforms applied to the rendered images *before*
            the resize (e.g. sensor noise, which is defined at 256 x 256).
        transforms: transforms appended after the standard pipeline.
        assets: LIBERO asset root for other distributions (default: the
            installed one, or ``$NOWWAM_LIBERO_ASSETS``).
        distractors: a :class:`~nowwam.envs.perturbations.distractors.Distractors`
            to add objects (placement then comes from LIBERO's seeded sampling,
            since stored init states no longer fit).
        env_kwargs: extra ``OffScreenRenderEnv`` kwargs.
        device: output device.
        read_every: render the cameras only for the observations of policy
            steps ``0, read_every, 2 * read_every, ...`` (what a chunked policy
            replanning every ``read_every`` steps reads; the other steps'
            images are black). Physics and success run every step, and the
            rendered frames are identical to an always-rendering env's.
            ``None`` (default): render every step. See
            :mod:`nowwam.envs.frame_gate`.
        chunked: ready for a chunk-executing policy (TorchRL's ``MultiStepActorWrapper``, what
            ``NowWAMPolicy`` is run with): the env gets an ``InitTracker`` and a batch dimension of
            one, ``for_chunked_policy(env)`` (:mod:`nowwam.envs.chunked`). Without it that wrapper
            stops with ``KeyError: No init key``. Default ``False``: an unbatched env, one action
            per step.

    Returns:
        The transformed env. ``env.base_env`` is a :class:`~nowwam.envs._libero_build.HookedLiberoWrapper`
        (TorchRL's ``LiberoWrapper``; ``task_suite`` / ``task_id`` set), ``env.base_env.sim_env`` the
        hooked LIBERO env.

    Examples:
        >>> env = make_libero_env("libero_spatial", 0, image_size=64, render_size=64)  # doctest: +SKIP
        >>> env.reset()["observation", "state"].shape  # doctest: +SKIP
        torch.Size([8])
    """
    ensure_headless_gl()  # before anything imports robosuite (it picks its GL backend on import)
    _apply_asset_setting(assets)
    if suite not in LIBERO_SUITES:
        raise ValueError(f"unknown LIBERO suite {suite!r}; use one of {LIBERO_SUITES}")
    step_limit(suite, max_steps)  # a bad suite / limit is named before the benchmark is read
    from torchrl.envs.libs.libero import _ensure_libero_config

    _ensure_libero_config()
    from libero.libero import benchmark, get_libero_path

    bench = benchmark.get_benchmark_dict()[suite]()
    if not 0 <= int(task_id) < bench.n_tasks:
        raise ValueError(f"task_id {task_id} out of range for {suite!r} ({bench.n_tasks} tasks)")
    task = bench.get_task(int(task_id))
    # this distribution ships .npz init states; LiberoEnv's own loader expects
    # torch-pickled .pruned_init files, so load them through the benchmark
    init_states = bench.get_task_init_states(int(task_id))
    if not 0 <= init_state_id < len(init_states):
        raise ValueError(f"init_state_id {init_state_id} out of range ({len(init_states)} init states)")
    if init_state_mode == "cycle" and init_state_id:
        init_states = init_states[init_state_id:]
    bddl_file = bench.get_task_bddl_file_path(int(task_id))
    if distractors is not None:
        # a rewritten task: same task metadata, another BDDL file; stored init states no longer fit
        bddl_file = distractors.write(bddl_file)
        init_states, init_state_mode = None, "random"

    def make_raw(size: int, kwargs: dict):
        from libero.libero.envs import OffScreenRenderEnv

        return OffScreenRenderEnv(bddl_file_name=str(bddl_file), camera_heights=size, camera_widths=size, **kwargs)

    source = SimSource(
        make_raw=make_raw, instruction=str(task.language), init_states=init_states, init_state_mode=init_state_mode,
        init_state_id=init_state_id, assets_root=lambda: get_libero_path("assets"),
        assets_setting=f"make_libero_env(assets=...) / ${ASSETS_ENV_VAR}",
        attributes={"task_suite": suite, "task_id": int(task_id)},
    )
    return build_libero_schema_env(
        source, suite=suite, image_size=image_size, render_size=render_size, wrist=wrist, side_by_side=side_by_side,
        settle_steps=settle_steps, max_steps=max_steps, seed=seed, render=render, sim_hooks=sim_hooks,
        pixel_transforms=pixel_transforms, transforms=transforms, env_kwargs=env_kwargs, device=device,
        read_every=read_every, chunked=chunked,
    )
