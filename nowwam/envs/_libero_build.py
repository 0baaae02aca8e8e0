"""The one construction path of the LIBERO-schema envs (LIBERO and LIBERO-Plus).

:func:`~nowwam.envs.make_libero_env` and :func:`~nowwam.envs.make_liberoplus_env` differ only in
where the simulator comes from (which ``OffScreenRenderEnv`` class, which BDDL file, instruction and
init states, which extra hooks and record fields); each describes that as a :class:`SimSource` and
:func:`build_libero_schema_env` does the rest: step limit and horizon, hooks, the hooked simulator,
the TorchRL wrapper, the reset-render gate, the observation pipeline, render-only-when-read and the
chunked-policy wrapping.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.libs.libero import LiberoWrapper
from torchrl.envs.transforms import Transform

from nowwam.envs._mujoco_gl import ensure_headless_gl
from nowwam.envs.chunked import for_chunked_policy
from nowwam.envs.frame_gate import schedule_frame_reads
from nowwam.envs.image import ResizeImages, SideBySideImages
from nowwam.envs.paths import MissingAssetsError, missing_file_from_error
from nowwam.envs.sim_hooks import HookedSimEnv, RenderOptions, SimHook
from nowwam.envs.state import EEFQuatToAxisAngle
from nowwam.envs.step_limits import step_limit
from nowwam.keys import IMAGE_KEY, WRIST_IMAGE_KEY

__all__ = ["CheckedActionShape", "HookedLiberoWrapper", "SimSource", "build_libero_schema_env",
           "wrap_observation_pipeline"]


@dataclass
class SimSource:
    """Where one task's simulator comes from: what differs between LIBERO and LIBERO-Plus.

    Args:
        make_raw: ``(render_size, env_kwargs) -> OffScreenRenderEnv`` of the task.
        instruction: the language instruction the env reports.
        init_states: ``[N, D]`` stored init states (``None``: LIBERO's own seeded placement).
        init_state_mode: ``"cycle"``, ``"fixed"`` or ``"random"`` (TorchRL's ``LiberoWrapper``).
        init_state_id: the init state of ``"fixed"``.
        assets_root: ``() -> str``, the asset root a missing file is reported under.
        assets_setting: the setting that points at the assets (named in the error).
        hooks: hooks appended after the caller's ``sim_hooks`` (e.g. LIBERO-Plus's robot pose).
        obs_postprocess: ``f(raw_env) -> (f(obs) -> obs)``: the per-frame post-processing of
            :class:`~nowwam.envs.HookedSimEnv`, made for the raw env once it is built (e.g. LIBERO-Plus's
            noise reads the raw env's noise level).
        attributes: set on the TorchRL base env (task metadata read by the harness).
    """

    make_raw: Callable[[int, dict], Any]
    instruction: str
    init_states: Any
    init_state_mode: str
    init_state_id: int
    assets_root: Callable[[], str]
    assets_setting: str
    hooks: Sequence[SimHook] = ()
    obs_postprocess: Callable[[Any], Callable] | None = None
    attributes: dict[str, Any] = field(default_factory=dict)


class CheckedActionShape:
    """Mixin of the TorchRL LIBERO envs: refuse a wrong-shaped action by name (robosuite would say "expected 7, got 1")."""

    _expected_action_shape: tuple[int, ...] | None = None

    def _step(self, tensordict):
        action = tensordict.get("action")
        expected = self._expected_action_shape
        if expected is None:  # looked up once: the spec is fixed after construction (a lookup per step costs)
            expected = self._expected_action_shape = tuple(self.full_action_spec["action"].shape)
        if tuple(action.shape) != expected:
            # typically MultiStepActorWrapper on this unbatched env
            raise ValueError(
                f"LIBERO action of shape {tuple(action.shape)}, expected {expected}. A chunk-executing policy "
                "(torchrl's MultiStepActorWrapper) needs the env wrapped by nowwam.envs.for_chunked_policy(env), "
                "or make_libero_env(..., chunked=True); see docs/torchrl_patterns.md"
            )
        return super()._step(tensordict)


class HookedLiberoWrapper(CheckedActionShape, LiberoWrapper):
    """TorchRL's :class:`~torchrl.envs.LiberoWrapper` around a :class:`~nowwam.envs.HookedSimEnv`."""

    @property
    def sim_env(self) -> HookedSimEnv:
        """The hooked LIBERO ``ControlEnv`` (``.inner`` is the raw one)."""
        return self._env


def build_libero_schema_env(
    source: SimSource,
    *,
    suite: str,
    image_size: int | None,
    render_size: int,
    wrist: bool,
    side_by_side: bool,
    settle_steps: int,
    max_steps: str | int,
    seed: int | None,
    render: RenderOptions | None,
    sim_hooks: Sequence[SimHook],
    pixel_transforms: Sequence[Transform],
    transforms: Sequence[Transform],
    env_kwargs: dict | None,
    device,
    read_every: int | None,
    chunked: bool,
) -> TransformedEnv:
    """Build a LIBERO-schema TorchRL env from a :class:`SimSource` (arguments as in ``make_libero_env``)."""
    ensure_headless_gl()
    if int(settle_steps) < 0:
        raise ValueError(f"settle_steps must be >= 0, got {settle_steps}")
    limit = step_limit(suite, max_steps)
    env_kwargs = dict(env_kwargs or {})
    # robosuite's own horizon would truncate before ours otherwise
    env_kwargs.setdefault("horizon", max(1000, limit + settle_steps + 1))
    hooks = list(sim_hooks)
    if render is not None and not render.is_default():
        hooks.insert(0, render)
    hooks.extend(source.hooks)
    try:
        raw = source.make_raw(render_size, env_kwargs)
        post = None if source.obs_postprocess is None else source.obs_postprocess(raw)
        sim_env = HookedSimEnv(raw, hooks, seed=seed, obs_postprocess=post)
        base = HookedLiberoWrapper(
            env=sim_env,
            instruction=source.instruction,
            init_states=source.init_states,
            init_state_mode=source.init_state_mode,
            init_state_id=source.init_state_id if source.init_state_mode == "fixed" else 0,
            camera="agentview",
            wrist_camera="robot0_eye_in_hand" if wrist else None,
            max_episode_steps=limit,
            settle_steps=settle_steps,
            flip_image=True,
            device=device,
        )
    except (FileNotFoundError, ValueError) as err:
        missing = missing_file_from_error(err)
        if missing is None:
            raise
        raise MissingAssetsError([missing], source.assets_root(), source.assets_setting) from err
    for name, value in source.attributes.items():
        setattr(base, name, value)
    # a reset renders only the observation the policy reads (nowwam.envs.frame_gate)
    sim_env.expects_init_state = source.init_states is not None
    sim_env.frames.settle_steps = int(settle_steps)
    env = wrap_observation_pipeline(
        base, image_size=image_size, render_size=render_size, wrist=wrist, side_by_side=side_by_side,
        pixel_transforms=pixel_transforms, transforms=transforms, seed=seed,
    )
    if read_every is not None:
        schedule_frame_reads(env, read_every)
    return for_chunked_policy(env) if chunked else env


def wrap_observation_pipeline(
    base,
    *,
    image_size: int | None,
    wrist: bool,
    side_by_side: bool,
    pixel_transforms: Sequence[Transform] = (),
    transforms: Sequence[Transform] = (),
    seed: int | None = None,
    render_size: int | None = None,
) -> TransformedEnv:
    """Add the NowWAM observation transforms to a LIBERO-schema env.

    ``render_size``: the side the cameras render at; a resize to that same side (a no-op, which
    :func:`~nowwam.envs.image.resize_uint8` returns unchanged) is left out of the chain, since it
    would only cost a transform call per step. A pixel transform may change the size, so the resize
    stays whenever there is one.
    """
    image_keys = [IMAGE_KEY, WRIST_IMAGE_KEY] if wrist else [IMAGE_KEY]
    chain: list[Transform] = [EEFQuatToAxisAngle(), *pixel_transforms]
    if image_size is not None and (pixel_transforms or render_size is None or int(image_size) != int(render_size)):
        chain.append(ResizeImages(image_size, in_keys=image_keys))
    if side_by_side:
        if not wrist:
            raise ValueError("side_by_side=True needs wrist=True")
        chain.append(SideBySideImages())
    chain.extend(transforms)
    env = TransformedEnv(base, Compose(*chain))
    if seed is not None:
        env.set_seed(seed)
    return env
