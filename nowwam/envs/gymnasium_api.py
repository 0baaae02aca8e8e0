"""The LIBERO and LIBERO-Plus envs through gymnasium's API.

For code that speaks gymnasium rather than TorchRL (a LeRobot-style eval loop,
``gymnasium.vector``, Stable-Baselines-style tools), :class:`GymnasiumEnv` wraps
any of nowwam's TorchRL envs (same simulator, perturbations and observation
pipeline; nothing is re-implemented) and :func:`register_envs` registers:

* ``nowwam/LIBERO-v0``: ``gymnasium.make("nowwam/LIBERO-v0", suite="libero_object", task_id=0, ...)``,
  every other keyword goes to :func:`~nowwam.envs.make_libero_env`;
* ``nowwam/LIBERO-Plus-v0``: ``gymnasium.make("nowwam/LIBERO-Plus-v0", suite=..., task=...)``,
  keywords to :func:`~nowwam.envs.liberoplus.make_liberoplus_env`.

Importing this module registers them; ``gymnasium.make("nowwam.envs.gymnasium_api:nowwam/LIBERO-v0")``
imports it for you. A bare ``gymnasium.make("nowwam/LIBERO-v0")`` needs that import first: gymnasium
>= 1.0 (which LIBERO requires) removed the ``gymnasium.envs`` entry-point plugins through which a
package could register ids when gymnasium is imported. ``docs/envs.md`` ("Through gymnasium") shows
both forms.

Observations are a ``spaces.Dict``: ``"image"`` and ``"wrist_image"`` as ``uint8 (H, W, 3)``
(gymnasium's channel-last convention; the TorchRL env is channel-first), ``"state"`` (8 floats)
and ``"instruction"`` as a ``spaces.Text``. Actions are the 7-dim delta end-effector command in
``[-1, 1]``. ``terminated`` is task success, ``truncated`` the episode step limit.

``reset(seed=s)`` re-seeds the simulator; the init state comes from
``reset(options={"init_state_id": k})`` or stays the one given at construction, so two resets
with the same seed and options start identically (what ``gymnasium.utils.env_checker.check_env``
requires).
"""
from __future__ import annotations

import string
from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from torchrl.envs import EnvBase

from nowwam.keys import ACTION_KEY, IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY, WRIST_IMAGE_KEY

__all__ = ["GymnasiumEnv", "INSTRUCTION_CHARSET", "make_libero_gymnasium", "make_liberoplus_gymnasium",
           "register_envs"]

#: Characters an instruction may hold (LIBERO and LIBERO-Plus prompts use letters, digits, spaces and
#: a little punctuation); ``spaces.Text``'s default charset has no space.
INSTRUCTION_CHARSET = frozenset(string.ascii_letters + string.digits + " .,;:'\"!?-_()/&%+")
#: Longest instruction accepted (the longest LIBERO-Plus language perturbation is ~300 characters).
MAX_INSTRUCTION_LENGTH = 1024


def _channel_last(image: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(image.permute(1, 2, 0).cpu().numpy())


class GymnasiumEnv(gymnasium.Env):
    """A gymnasium ``Env`` over one of nowwam's (unbatched) TorchRL envs.

    Args:
        env: a TorchRL env with ``batch_size == ()``, writing the :mod:`nowwam.keys` observation keys
            (``make_libero_env`` / ``make_liberoplus_env`` output).
        init_state_id: the init state a reset starts from unless ``options["init_state_id"]`` says
            otherwise (set on the env's ``init_state_id`` / episode counter).
        render_mode: ``None`` or ``"rgb_array"`` (the agent-view frame the policy sees).

    Examples:
        >>> env = gymnasium.make("nowwam/LIBERO-v0", suite="libero_object", task_id=0,
        ...                      image_size=64, render_size=64)  # doctest: +SKIP
        >>> obs, info = env.reset(seed=0)  # doctest: +SKIP
        >>> obs["image"].shape, obs["instruction"][:24]  # doctest: +SKIP
        ((64, 64, 3), 'pick up the alphabet soup')
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, env: EnvBase, *, init_state_id: int = 0, render_mode: str | None = None) -> None:
        if tuple(env.batch_size) != ():
            raise ValueError(f"GymnasiumEnv wraps an unbatched env; got batch_size {tuple(env.batch_size)}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.env = env
        self.render_mode = render_mode
        self.init_state_id = int(init_state_id)
        obs_spec = env.observation_spec
        if IMAGE_KEY not in obs_spec.keys(True, True):
            raise KeyError(f"the wrapped env has no {IMAGE_KEY} observation (keys: {list(obs_spec.keys(True, True))})")
        c, h, w = obs_spec[IMAGE_KEY].shape
        observation = {"image": spaces.Box(0, 255, (h, w, c), np.uint8)}
        self._wrist = WRIST_IMAGE_KEY in obs_spec.keys(True, True)
        if self._wrist:
            c, h, w = obs_spec[WRIST_IMAGE_KEY].shape
            observation["wrist_image"] = spaces.Box(0, 255, (h, w, c), np.uint8)
        observation["state"] = spaces.Box(-np.inf, np.inf, tuple(obs_spec[STATE_KEY].shape), np.float32)
        observation["instruction"] = spaces.Text(MAX_INSTRUCTION_LENGTH, min_length=0, charset=INSTRUCTION_CHARSET)
        self.observation_space = spaces.Dict(observation)
        action = env.full_action_spec[ACTION_KEY]
        low = np.broadcast_to(action.space.low.cpu().numpy(), action.shape).astype(np.float32)
        high = np.broadcast_to(action.space.high.cpu().numpy(), action.shape).astype(np.float32)
        self.action_space = spaces.Box(low, high, tuple(action.shape), np.float32)
        self._last_image: np.ndarray | None = None

    # -- gymnasium API ------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"init_state_id"}
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; supported: ['init_state_id']")
        if seed is not None:
            self.env.set_seed(int(seed))
        self._select_init_state(int(options.get("init_state_id", self.init_state_id)))
        td = self.env.reset()
        return self._observation(td), {"success": bool(td.get("success", torch.zeros(())).item())}

    def step(self, action):
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError(f"action holds NaN or inf: {action}")
        td = self.env.rand_action()
        td.set(ACTION_KEY, torch.as_tensor(action, dtype=td.get(ACTION_KEY).dtype))
        nxt = self.env.step(td)["next"]
        success = bool(nxt.get("success", torch.zeros(())).item())
        terminated = success or bool(nxt.get("terminated", torch.zeros((), dtype=torch.bool)).item())
        truncated = bool(nxt.get("truncated", torch.zeros((), dtype=torch.bool)).item()) and not terminated
        reward = float(nxt.get("reward", torch.zeros(1)).sum().item())
        return self._observation(nxt), reward, terminated, truncated, {"success": success}

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self._last_image

    def close(self):
        self.env.close()

    # -- helpers ------------------------------------------------------------------------------
    def _select_init_state(self, init_state_id: int) -> None:
        base = self.env.base_env if hasattr(self.env, "base_env") else self.env
        states = getattr(base, "init_states", None)
        if states is None:  # a layout task samples its own placement: nothing to choose
            return
        if not 0 <= init_state_id < len(states):
            raise ValueError(f"init_state_id {init_state_id} out of range ({len(states)} init states)")
        base.init_state_mode, base.init_state_id = "fixed", init_state_id  # the chosen state, every reset

    def _observation(self, td) -> dict[str, Any]:
        obs = {"image": _channel_last(td.get(IMAGE_KEY))}
        if self._wrist:
            obs["wrist_image"] = _channel_last(td.get(WRIST_IMAGE_KEY))
        obs["state"] = td.get(STATE_KEY).detach().cpu().numpy().astype(np.float32)
        instruction = td.get_non_tensor(INSTRUCTION_KEY, None) if INSTRUCTION_KEY in td.keys(True) else None
        if isinstance(instruction, (list, tuple)):
            instruction = instruction[0]
        text = str(instruction) if instruction is not None else ""
        bad = sorted(set(text) - INSTRUCTION_CHARSET)
        if bad:  # say so instead of returning an observation outside the space
            raise ValueError(f"instruction {text!r} holds characters outside INSTRUCTION_CHARSET: {bad}")
        obs["instruction"] = text
        self._last_image = obs["image"]
        return obs


def make_libero_gymnasium(suite: str, task_id: int, *, init_state_id: int = 0, render_mode: str | None = None,
                          **kwargs: Any) -> GymnasiumEnv:
    """``nowwam/LIBERO-v0``: one LIBERO task; ``kwargs`` go to :func:`~nowwam.envs.make_libero_env`."""
    from nowwam.envs.libero import make_libero_env

    env = make_libero_env(suite, task_id, init_state_mode="fixed", init_state_id=init_state_id, **kwargs)
    return GymnasiumEnv(env, init_state_id=init_state_id, render_mode=render_mode)


def make_liberoplus_gymnasium(suite: str, task: str | int, *, init_state_id: int = 0,
                              render_mode: str | None = None, **kwargs: Any) -> GymnasiumEnv:
    """``nowwam/LIBERO-Plus-v0``: one LIBERO-Plus task; ``kwargs`` go to ``make_liberoplus_env``."""
    from nowwam.envs.liberoplus import make_liberoplus_env

    env = make_liberoplus_env(suite, task, init_state_id=init_state_id, **kwargs)
    return GymnasiumEnv(env, init_state_id=init_state_id, render_mode=render_mode)


_ENTRY_POINTS: dict[str, Callable[..., GymnasiumEnv]] = {
    "nowwam/LIBERO-v0": make_libero_gymnasium,
    "nowwam/LIBERO-Plus-v0": make_liberoplus_gymnasium,
}


def register_envs() -> list[str]:
    """Register the nowwam ids with gymnasium (idempotent); returns them.

    Examples:
        >>> ids = register_envs()
        >>> ids, all(i in gymnasium.registry for i in ids)
        (['nowwam/LIBERO-v0', 'nowwam/LIBERO-Plus-v0'], True)
    """
    for env_id, factory in _ENTRY_POINTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=f"{__name__}:{factory.__name__}",
                               disable_env_checker=True)  # check_env runs in the tests instead
    return list(_ENTRY_POINTS)


register_envs()
