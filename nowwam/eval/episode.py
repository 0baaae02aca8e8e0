"""One evaluation episode in this process: chunked execution, error isolation, the episode's video.

:class:`EpisodeRunner` runs :class:`~nowwam.eval.EvalTask` episodes one after
the other, reusing an env across the episodes of one task; the harness
(:func:`nowwam.eval.evaluate`) drives it here or in worker processes
(:mod:`nowwam.eval.workers`).
"""
from __future__ import annotations

import os
import time
import traceback
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import BatchSizeTransform, InitTracker, TransformedEnv
from torchrl.modules import MultiStepActorWrapper

from nowwam.eval.records import episode_record
from nowwam.eval.tasks import EvalTask, episode_file_name, make_task_env
from nowwam.keys import IMAGE_KEY, INSTRUCTION_KEY, WRIST_IMAGE_KEY

__all__ = ["EpisodeRunner", "chunked"]


def chunked(policy: TensorDictModuleBase, chunk_size: int | None = 16, execute: int | None = 12) -> TensorDictModuleBase:
    """Wrap a chunk-emitting policy in :class:`~torchrl.modules.MultiStepActorWrapper`.

    ``chunk_size=None`` returns ``policy`` unchanged (it emits one action per call).
    """
    if chunk_size is None or isinstance(policy, MultiStepActorWrapper):
        return policy
    return MultiStepActorWrapper(policy, n_steps=chunk_size, replan_interval=execute)


class _CheckFrameRendered(TensorDictModuleBase):
    """Refuse to run the policy on an observation whose frames were not rendered.

    Guards render-only-when-read: the env's schedule and the chunk wrapper's
    replanning must agree, or the policy would silently see black frames.
    """

    def __init__(self, policy: TensorDictModuleBase):
        super().__init__()
        self.policy = policy
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)
        self.gate = None  # the current env's FrameGate (None: always rendered)

    def forward(self, tensordict):
        if self.gate is not None and not self.gate.last_rendered:
            raise RuntimeError(
                f"the policy read the observation of a step whose frames were not rendered (gate at sim step "
                f"{self.gate.steps}, read_every={self.gate.read_every}); render-only-when-read is out of sync "
                "with the chunk wrapper: pass render_every_step=True"
            )
        return self.policy(tensordict)


def _add_batch_dim(data):
    return data.reshape(1)


class _FitAction(TensorDictModuleBase):
    """Reshape the dispatched action to the env's action shape.

    On a batch-less env :class:`~torchrl.modules.MultiStepActorWrapper` hands
    the policy a batch of one and dispatches ``[1, action_dim]``; LIBERO wants
    ``[action_dim]``.
    """

    def __init__(self, policy: TensorDictModuleBase, shape: tuple[int, ...], action_key="action"):
        super().__init__()
        self.policy, self.shape, self.action_key = policy, shape, action_key
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)

    def forward(self, tensordict):
        tensordict = self.policy(tensordict)
        action = tensordict.get(self.action_key)
        if action.numel() != torch.Size(self.shape).numel():
            raise RuntimeError(
                f"policy produced {self.action_key!r} of shape {tuple(action.shape)}; the env expects {self.shape}"
            )
        tensordict.set(self.action_key, action.reshape(self.shape))
        return tensordict


def _error_text(err: BaseException) -> str:
    tb = traceback.format_exception(type(err), err, err.__traceback__)
    return f"{type(err).__name__}: {err}\n" + "".join(tb[-3:])


class EpisodeRunner:
    """Runs episodes in the current process, reusing an env across episodes of one task.

    Args:
        policy: a TensorDict policy (already chunked or not, see ``chunk_size``).
        env_fn: ``env_fn(task, **env_options) -> EnvBase``.
        env_options: extra kwargs of ``env_fn``.
        chunk_size / execute: chunk execution (``chunk_size=None``: policy
            returns single actions).
        video_dir: if set, write ``<video_dir>/<key>.mp4`` (or ``.gif``).
        video_keys: with ``video_dir``, record only the episodes with these
            keys (``None``: every episode). Episodes without a video keep
            render-only-when-read, so a few videos do not slow the whole run.
        max_steps: rollout cap when the env has no ``max_episode_steps``.
        render_every_step: render the cameras at every step even when no
            video is recorded (default: only at the steps the policy reads).
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        env_fn: Callable[..., Any] = make_task_env,
        env_options: dict[str, Any] | None = None,
        *,
        chunk_size: int | None = 16,
        execute: int | None = 12,
        video_dir: str | os.PathLike | None = None,
        video_keys: Iterable[str] | None = None,
        max_steps: int = 1000,
        render_every_step: bool = False,
    ):
        self._read_every = None
        self._frame_check = None
        if chunk_size is not None and not isinstance(policy, MultiStepActorWrapper) and not render_every_step:
            self._frame_check = policy = _CheckFrameRendered(policy)
            self._read_every = execute if execute is not None else chunk_size
        self.policy = chunked(policy, chunk_size, execute)
        self.env_fn = env_fn
        self.env_options = dict(env_options or {})
        self.video_dir = None if video_dir is None else Path(video_dir)
        self.video_keys = None if video_keys is None else frozenset(video_keys)
        self.max_steps = max_steps
        self._env = None
        self._env_key = None

    def _get_env(self, task: EvalTask):
        if self._env is not None and self._env_key == task.env_key():
            base = self._env.base_env
            if hasattr(base, "init_state_id"):
                base.init_state_id = int(task.episode)
                return self._env
            if getattr(base, "reusable_across_episodes", False):  # episodes differ by their seed only
                return self._env
        self.close()
        env = self.env_fn(task, **self.env_options)
        if not isinstance(env, TransformedEnv):
            env = TransformedEnv(env)
        if env.batch_size == torch.Size([]):
            # MultiStepActorWrapper caches chunks with a batch dim: give the env one
            env.append_transform(BatchSizeTransform(reshape_fn=_add_batch_dim))
        env.append_transform(InitTracker())
        self._env, self._env_key = env, task.env_key()
        return env

    def _wants_video(self, task: EvalTask) -> bool:
        return self.video_dir is not None and (self.video_keys is None or task.key in self.video_keys)

    def _schedule_frames(self, env, every_step: bool) -> None:
        # per episode: an episode with a video needs every frame, the others only the frames the policy reads
        from nowwam.envs.frame_gate import schedule_frame_reads

        if self._frame_check is None:
            return
        on_read = schedule_frame_reads(env, None if every_step else self._read_every)
        self._frame_check.gate = env.base_env.sim_env.frames if on_read else None

    def close(self) -> None:
        if self._env is not None:
            try:
                self._env.close()
            except Exception:  # noqa: BLE001 - a broken env must not stop the run
                pass
        self._env = self._env_key = None
        if self._frame_check is not None:
            self._frame_check.gate = None

    def run(self, task: EvalTask) -> dict[str, Any]:
        start = time.perf_counter()
        record = episode_record(task)
        try:
            env = self._get_env(task)
            video = self._wants_video(task)
            self._schedule_frames(env, every_step=video)
            env.set_seed(task.seed)
            torch.manual_seed(task.seed)
            limit = getattr(env.base_env, "max_episode_steps", None) or self.max_steps
            policy = _FitAction(self.policy, tuple(env.action_spec.shape))
            with torch.no_grad():
                rollout = env.rollout(limit, policy, break_when_any_done=True)
            # what the env says about itself (e.g. RoboCasa: stand_in_assets) goes into the record
            record.update(getattr(env.base_env, "episode_record_fields", dict)())
            record["steps"] = int(rollout.shape[-1])
            record["success"] = bool(rollout["next", "success"].any()) if ("next", "success") in rollout.keys(True) else False
            if INSTRUCTION_KEY in rollout.keys():
                instruction = rollout.reshape(-1)[0].get(INSTRUCTION_KEY)
                instruction = getattr(instruction, "data", instruction)  # NonTensorData -> str
                record["instruction"] = instruction if isinstance(instruction, str) else str(instruction)
        except Exception as err:  # noqa: BLE001 - isolate the failing env, keep the run going
            record["error"] = _error_text(err)
            self.close()
        else:
            if video:
                self._record_video(task, rollout, record)
        record["time_s"] = round(time.perf_counter() - start, 3)
        return record

    def _record_video(self, task: EvalTask, rollout, record: dict[str, Any]) -> None:
        # the outcome is already decided: a video that cannot be written (read-only or full disk,
        # no frames) is a warning on the record, never an error of the episode
        try:
            record["video"] = str(self._save_video(task, rollout))
        except Exception as err:  # noqa: BLE001
            record["video_error"] = f"{type(err).__name__}: {err}"
            warnings.warn(f"episode {task.key}: video not written ({record['video_error']})", RuntimeWarning, stacklevel=2)

    def _save_video(self, task: EvalTask, rollout) -> Path:
        from nowwam.eval.video import save_video

        keys = rollout["next"].keys(True)
        frames = rollout["next", *IMAGE_KEY]
        if WRIST_IMAGE_KEY in keys:
            frames = torch.cat([frames, rollout["next", *WRIST_IMAGE_KEY]], -1)
        # readable and unique: long LIBERO-Plus keys are cut, the digest keeps them apart
        name = episode_file_name(task.key)
        return save_video(frames.reshape(-1, *frames.shape[-3:]), self.video_dir / f"{name}.mp4")
