"""RoboCasa GR1 tabletop tasks as TorchRL environments, simulated in another interpreter.

:class:`RoboCasaGR1Env` is an :class:`~torchrl.envs.EnvBase` in the user's
process; the simulator (``_sim.py``) runs in a worker started with the
RoboCasa virtual environment's Python through :mod:`nowwam.envs.bridge`
(``praxis-robocasa-gr1`` pins numpy 2.2.5 / MuJoCo 3.3.1 / robosuite 1.5,
which cannot share an environment with LIBERO's numpy < 2 / robosuite 1.4).

Entries (the LIBERO envs' schema, :mod:`nowwam.keys`):

* ``("observation", "image")``: ego-view camera ``uint8 [3, H, W]``, upright,
  centre-cropped to ``crop_size`` then resized to ``image_size``;
* ``("observation", "wrist_image")`` (``wrist=True``): right-hand camera, same pipeline;
* ``("observation", "state")``: ``float32 [29]``, the joint positions in the
  action layout (right arm 7, left arm 7, waist 3, right hand 6, left hand 6);
* ``("observation", "proprio")``: RoboCasa's 180-dim proprio vector;
* ``language_instruction`` (non-tensor, at the root), ``success``;
* action: ``float32 [29]`` absolute joint targets in the same layout, bounded
  by the joint ranges (hands: [-1, 1]).

An episode ends on success or after ``max_steps`` (720) steps. Each reset
uses the next seed: ``set_seed(k)`` then ``reset()`` is episode ``k`` of the
protocol (seeds 0-49).
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.transforms import Transform

from nowwam.envs.bridge import BridgeProcess, WorkerCallError
from nowwam.envs.image import ResizeImages
from nowwam.envs.robocasa.assets import MissingRoboCasaAssetsError, missing_assets_message
from nowwam.envs.robocasa.settings import robocasa_assets, robocasa_python
from nowwam.envs.robocasa.tasks import MAX_STEPS, resolve_task
from nowwam.envs.step_limits import RENAMED_STEP_LIMITS, STEP_LIMIT_NAMES
from nowwam.keys import IMAGE_KEY, WRIST_IMAGE_KEY
from nowwam.renamed import renamed_value

__all__ = ["SIM_TARGET", "RoboCasaGR1Env", "make_robocasa_env"]

#: the bridge target: the standalone simulator server
SIM_TARGET = f"{Path(__file__).with_name('_sim.py')}:make_server"


def _image(array: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(array)).permute(2, 0, 1).contiguous()


class RoboCasaGR1Env(EnvBase):
    """One RoboCasa GR1 tabletop task through the simulator bridge.

    Args:
        task: one of :data:`~nowwam.envs.robocasa.ROBOCASA_TASKS` or a
            ``gr1_unified/<Task>_GR1ArmsAndWaistFourierHands_Env`` id.

    Keyword Args:
        python: the RoboCasa interpreter (default ``$NOWWAM_ROBOCASA_PYTHON``
            or the cached venv, :func:`~nowwam.envs.robocasa.settings.robocasa_python`).
        assets: RoboCasa's asset folder (default ``$NOWWAM_ROBOCASA_ASSETS`` or the package's).
        allow_stand_in: accept stand-in assets (they are reported in
            :attr:`stand_in_assets` and in every evaluation record).
        wrist: also render the right-hand camera.
        render_size: side of the rendered frames.
        crop_size: side of the centre crop taken from them (``None``: none).
        max_steps: steps per episode (the protocol: 720).
        settle_steps: steps after each reset that hold the initial joint pose
            (not counted in ``max_steps``; the protocol uses 0).
        timeout: seconds one reset / step may take before the worker is killed.
        build_timeout: seconds the worker may take to import RoboCasa and build the task.
        device: output device.
        echo_stderr: log the simulator's stderr lines (see :class:`~nowwam.envs.bridge.BridgeProcess`).

    Attributes:
        stand_in_assets (bool): the task was built from stand-in assets.
        max_episode_steps (int): ``max_steps``.
    """

    #: the evaluation harness may keep one instance over several episodes (seed changes only)
    reusable_across_episodes = True

    def __init__(
        self,
        task: str,
        *,
        python: str | os.PathLike | None = None,
        assets: str | os.PathLike | None = None,
        allow_stand_in: bool = True,
        wrist: bool = False,
        render_size: int = 256,
        crop_size: int | None = 224,
        max_steps: int = MAX_STEPS,
        settle_steps: int = 0,
        timeout: float = 60.0,
        build_timeout: float = 300.0,
        device: str | torch.device | None = None,
        echo_stderr: bool = False,
    ):
        self.task = resolve_task(task, strict=not str(task).startswith("gr1_unified/"))
        if not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
        if not isinstance(settle_steps, int) or settle_steps < 0:
            raise ValueError(f"settle_steps must be an int >= 0, got {settle_steps!r}")
        if not isinstance(render_size, int) or render_size < 8:
            raise ValueError(f"render_size must be an int >= 8, got {render_size!r}")
        if crop_size is not None and (not isinstance(crop_size, int) or not 8 <= crop_size <= render_size):
            raise ValueError(f"crop_size must be None or an int in 8..render_size={render_size}, got {crop_size!r}")
        super().__init__(device=device, batch_size=torch.Size([]))
        self.max_episode_steps, self.settle_steps, self.wrist = max_steps, settle_steps, bool(wrist)
        self._build_timeout = float(build_timeout)
        self._seed: int | None = None
        self._steps = 0
        self._instruction = ""
        self._bridge = BridgeProcess(
            robocasa_python(python), SIM_TARGET,
            {"task": self.task, "cameras": ["ego", "wrist"] if wrist else ["ego"],
             "render_size": [render_size, render_size], "crop_size": crop_size, "assets_root": robocasa_assets(assets)},
            timeout=timeout, start_timeout=build_timeout, echo_stderr=echo_stderr,
        )
        try:
            report = self._bridge.call("check_assets")
            if not report["complete"]:
                raise MissingRoboCasaAssetsError(missing_assets_message(report))
            self.stand_in_assets = bool(report["stand_in"])
            self.assets_root = str(report["root"])
            if self.stand_in_assets and not allow_stand_in:
                raise MissingRoboCasaAssetsError(
                    f"{self.assets_root} holds nowwam STAND-IN assets (NOWWAM_STAND_IN_ASSETS.json) and "
                    "allow_stand_in=False; install RoboCasa's real assets there or point assets= at them")
            try:
                built = self._bridge.call("build", timeout=build_timeout)
            except WorkerCallError as err:
                if err.remote_type == "KeyError" and "unknown RoboCasa task" in str(err):
                    raise ValueError(f"RoboCasa does not register task {self.task!r} (from {task!r})") from None
                if err.remote_type in ("FileNotFoundError", "ValueError") and ("Error opening file" in str(err)
                                                                                or "not found" in str(err)):
                    raise MissingRoboCasaAssetsError(f"building {self.task} needs a file RoboCasa lacks:\n{err}") from None
                raise
        except BaseException:
            self._bridge.close()
            raise
        self.build_seconds = float(built["build_s"])
        self._instruction = str(built["language"])
        self._make_specs(built)

    # --- specs ------------------------------------------------------------------------------------------
    def _make_specs(self, built: dict[str, Any]) -> None:
        h, w, c = (int(x) for x in built["image_shape"])
        observation = Composite(
            image=Unbounded(shape=(c, h, w), dtype=torch.uint8, device=self.device),
            state=Unbounded(shape=(29,), dtype=torch.float32, device=self.device),
            proprio=Unbounded(shape=(int(built["proprio_dim"]),), dtype=torch.float32, device=self.device),
            shape=(),
        )
        if self.wrist:
            wh, ww, wc = (int(x) for x in built["wrist_shape"])
            observation["wrist_image"] = Unbounded(shape=(wc, wh, ww), dtype=torch.uint8, device=self.device)
        self.observation_spec = Composite(
            observation=observation,
            language_instruction=NonTensor(shape=(), example_data=self._instruction, device=self.device),
            success=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            shape=(),
        )
        self.action_spec = Bounded(low=torch.as_tensor(built["low"]), high=torch.as_tensor(built["high"]),
                                   shape=(29,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            terminated=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            truncated=Categorical(2, dtype=torch.bool, shape=(1,), device=self.device),
            shape=(),
        )

    # --- episodes ---------------------------------------------------------------------------------------
    def _read(self, out: dict[str, Any]) -> TensorDict:
        obs = {"image": _image(out["image"]), "state": torch.from_numpy(out["state"]).float(),
               "proprio": torch.from_numpy(out["proprio"]).float()}
        if self.wrist:
            obs["wrist_image"] = _image(out["wrist_image"])
        return TensorDict({"observation": obs, "language_instruction": self._instruction,
                           "success": torch.tensor([bool(out["success"])])}, batch_size=[], device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        seed = self._seed
        if self._seed is not None:
            self._seed += 1  # the next reset is the next episode
        # a reset rebuilds RoboCasa's scene (a hard reset): as slow as a build on a busy machine
        out = self._bridge.call("reset", seed=seed, timeout=self._build_timeout)
        self._instruction = str(out["language"])
        for _ in range(self.settle_steps):
            out = self._bridge.call("step", action=out["state"].astype(np.float64))
        self._steps = 0
        td = self._read(out)
        td.update(self.full_done_spec.zero())
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if action.shape != (29,):
            raise ValueError(f"RoboCasa GR1 action must have shape (29,), got {tuple(action.shape)}")
        action = action.detach().to("cpu", torch.float64).numpy()
        if not np.isfinite(action).all():
            raise ValueError(f"non-finite RoboCasa action at dims {np.flatnonzero(~np.isfinite(action)).tolist()}")
        out = self._bridge.call("step", action=action)
        self._steps += 1
        td = self._read(out)
        success = bool(out["success"])
        truncated = self._steps >= self.max_episode_steps and not success
        td.set("reward", torch.tensor([float(out["reward"])], dtype=torch.float32))
        td.set("terminated", torch.tensor([success]))
        td.set("truncated", torch.tensor([truncated]))
        td.set("done", torch.tensor([success or truncated]))
        return td

    def _set_seed(self, seed: int | None) -> None:
        self._seed = None if seed is None else int(seed)

    def episode_record_fields(self) -> dict[str, Any]:
        """Extra fields the evaluation harness writes into each episode record."""
        return {"stand_in_assets": self.stand_in_assets, "robocasa_task": self.task}

    def close(self, *, raise_if_closed: bool = True) -> None:
        bridge = getattr(self, "_bridge", None)
        if bridge is not None:
            bridge.close()
        try:
            super().close(raise_if_closed=raise_if_closed)
        except TypeError:  # older torchrl without the keyword
            super().close()

    def __del__(self):
        bridge = self.__dict__.get("_bridge")
        if bridge is not None:
            bridge.close()


def make_robocasa_env(
    task: str,
    *,
    image_size: int | None = 224,
    render_size: int = 256,
    crop_size: int | None = 224,
    wrist: bool = False,
    max_steps: str | int = "standard",
    settle_steps: int = 0,
    seed: int | None = None,
    python: str | os.PathLike | None = None,
    assets: str | os.PathLike | None = None,
    allow_stand_in: bool = True,
    transforms: Sequence[Transform] = (),
    timeout: float = 60.0,
    build_timeout: float = 300.0,
    device=None,
    echo_stderr: bool = False,
) -> TransformedEnv:
    """One RoboCasa GR1 tabletop task as a :class:`~torchrl.envs.TransformedEnv` (see :class:`RoboCasaGR1Env`).

    Args:
        task: a protocol task name or a ``gr1_unified/...`` id.
        image_size: side of the images the policy gets (``None``: keep the crop).
        render_size / crop_size: rendered side and centre-crop side (the
            authors' policy reads one ego-view camera at 224 x 224).
        wrist: add the right-hand camera.
        max_steps: a name of :data:`~nowwam.envs.step_limits.STEP_LIMITS` (``"standard"`` /
            ``"long"``: both 720 on RoboCasa) or an int.
        settle_steps: hold-pose steps after each reset (0 in the protocol).
        seed: the first reset's seed (episode ``k`` of the protocol: seed ``k``).
        python / assets / allow_stand_in / timeout / build_timeout / echo_stderr:
            see :class:`RoboCasaGR1Env`.
        transforms: appended after the resize.
        device: output device.

    Examples:
        >>> env = make_robocasa_env("PnPCupToDrawerClose", image_size=64, render_size=64, crop_size=None)  # doctest: +SKIP
        >>> env.reset()["observation", "state"].shape  # doctest: +SKIP
        torch.Size([29])
    """
    if isinstance(max_steps, str):
        max_steps = renamed_value(max_steps, RENAMED_STEP_LIMITS, "max_steps")
        if max_steps not in STEP_LIMIT_NAMES:
            raise ValueError(f"max_steps must be one of {', '.join(map(repr, STEP_LIMIT_NAMES))} or an int, "
                             f"got {max_steps!r}")
        max_steps = MAX_STEPS
    base = RoboCasaGR1Env(task, python=python, assets=assets, allow_stand_in=allow_stand_in, wrist=wrist,
                          render_size=render_size, crop_size=crop_size, max_steps=max_steps, settle_steps=settle_steps,
                          timeout=timeout, build_timeout=build_timeout, device=device, echo_stderr=echo_stderr)
    chain: list[Transform] = []
    if image_size is not None:
        chain.append(ResizeImages(image_size, in_keys=[IMAGE_KEY, WRIST_IMAGE_KEY] if wrist else [IMAGE_KEY]))
    chain.extend(transforms)
    env = TransformedEnv(base, Compose(*chain))
    if seed is not None:
        env.set_seed(seed)
    return env
