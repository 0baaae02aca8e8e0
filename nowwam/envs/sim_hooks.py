"""Simulator-side hooks: render options and perturbations that edit MuJoCo.

TorchRL's :class:`~torchrl.envs.LiberoWrapper` drives a LIBERO ``ControlEnv``
as ``reset() -> set_init_state(s) -> settle steps -> step()...``. LIBERO's
default *hard reset* rebuilds the MuJoCo model and render context on every
``reset()``, and ``set_init_state`` overwrites the whole ``qpos``. So:

* model-level edits (camera pose, lights, materials, render flags) must be
  re-applied after every ``reset()``;
* state-level edits (robot joints, object placement) must be applied *after*
  the init state is set, otherwise the stored state silently undoes them.

:class:`HookedSimEnv` is a thin proxy around the ``ControlEnv`` that does
exactly that, then re-renders so the first frame the policy sees is already
the perturbed one. It renders only the reset observation the policy reads
(none when settle steps follow, the init state's when they do not; see
:mod:`nowwam.envs.frame_gate`). Each hook draws its episode parameters once per reset from
a seeded generator, so both passes use the same parameters and a seed
reproduces an episode.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nowwam.envs.frame_gate import FrameGate

__all__ = ["HookedSimEnv", "RenderOptions", "SimHook"]


class SimHook:
    """Base class of simulator hooks.

    Subclasses override any of :meth:`sample`, :meth:`apply_model`,
    :meth:`apply_state`. ``env`` is the LIBERO ``ControlEnv``: ``env.env`` is
    the robosuite environment, ``env.sim`` its ``MjSim``.
    """

    #: parameters drawn for the current episode (also written to eval records)
    params: dict[str, Any]

    #: True for a hook that must see every rendered frame (e.g. one that keeps
    #: state across frames); it turns render-only-when-read off.
    needs_frame_stream: bool = False

    def __init__(self) -> None:
        self.params = {}

    def sample(self, rng: np.random.Generator) -> None:
        """Draw this episode's parameters into :attr:`params`."""

    def apply_model(self, env) -> None:
        """Edit model fields (survive ``set_init_state``)."""

    def apply_state(self, env) -> None:
        """Edit the simulator state (re-applied after ``set_init_state``)."""


@dataclass
class RenderOptions(SimHook):
    """Render-speed options for the offscreen MuJoCo renderer.

    Turning reflections off roughly halves a frame on CPU rendering; shadows
    cost a little more. Both change pixels, so keep them identical between the
    data a policy was trained on and its evaluation when that matters.

    Args:
        reflections: render reflective materials (MuJoCo ``mjRND_REFLECTION``).
        shadows: render shadows (``mjRND_SHADOW``).
        skybox: render the skybox (``mjRND_SKYBOX``).

    Examples:
        >>> RenderOptions(reflections=False).flags()
        {'mjRND_REFLECTION': False, 'mjRND_SHADOW': True, 'mjRND_SKYBOX': True}
    """

    reflections: bool = True
    shadows: bool = True
    skybox: bool = True

    def __post_init__(self) -> None:
        SimHook.__init__(self)

    def flags(self) -> dict[str, bool]:
        return {"mjRND_REFLECTION": self.reflections, "mjRND_SHADOW": self.shadows, "mjRND_SKYBOX": self.skybox}

    def is_default(self) -> bool:
        return all(self.flags().values())

    def apply_model(self, env) -> None:
        import mujoco

        context = env.sim._render_context_offscreen
        if context is None:
            return
        for name, value in self.flags().items():
            context.scn.flags[getattr(mujoco.mjtRndFlag, name)] = int(value)


class HookedSimEnv:
    """Proxy around a LIBERO ``ControlEnv`` that applies :class:`SimHook` objects.

    Everything not overridden is forwarded to the wrapped env, so TorchRL's
    :class:`~torchrl.envs.LiberoWrapper` can drive it unchanged.

    Args:
        env: a LIBERO (or LIBERO-Plus) ``OffScreenRenderEnv``.
        hooks: hooks applied in order.
        seed: seed of the per-episode parameter generator.
        obs_postprocess: optional ``f(obs) -> obs`` applied to every raw
            observation dict this proxy returns (e.g. LIBERO-Plus sensor noise,
            which its own ``set_init_state`` forgets to apply).
    """

    def __init__(self, env, hooks: Sequence[SimHook] = (), seed: int | None = None, obs_postprocess=None):
        self._inner = env
        self.hooks = list(hooks)
        self._rng = np.random.default_rng(seed)
        self._obs_postprocess = obs_postprocess
        self.frames = FrameGate()

    def __getattr__(self, name: str):
        # only called for attributes not found on the proxy
        return getattr(self.__dict__["_inner"], name)

    @property
    def inner(self):
        """The wrapped ``ControlEnv``."""
        return self._inner

    def seed(self, seed: int) -> None:
        self._inner.seed(seed)
        self._rng = np.random.default_rng(seed)
        # LIBERO-Plus sensor noise and LIBERO placement sampling draw from the global numpy RNG
        np.random.seed(seed % 2**32)

    #: an init state is set after every reset (the reset's own observation is never read)
    expects_init_state: bool = False

    def _reads(self, phase: str) -> bool:
        """Whether the policy reads the observation of this reset phase (``"reset"`` / ``"init_state"``)."""
        gate = self.frames
        if not gate.skip_reset_renders:
            return True
        return gate.settle_steps == 0 and (phase == "init_state" or not self.expects_init_state)

    def _observe(self, read: bool = True) -> dict:
        # recompute observables from the current sim state; the cameras render only for the read pass
        robosuite_env = self._inner.env
        self.frames.attach(robosuite_env)
        robosuite_env.sim.forward()
        robosuite_env._post_process()
        with self.frames.only_if(not self.frames.skip_reset_renders):
            robosuite_env._update_observables(force=True)  # overwritten by the forced update below
        with self.frames.only_if(read):
            obs = robosuite_env._get_observations(force_update=True)
        self.frames.last_rendered = read
        return self._post(obs)

    def _post(self, obs):
        return obs if self._obs_postprocess is None else self._obs_postprocess(obs)

    #: the last raw observation dict handed to TorchRL (for checks and debugging)
    last_obs: dict | None = None

    def reset(self):
        self.frames.restart()
        self.frames.attach(self._inner.env)
        read = self._reads("reset")
        if not self.hooks:
            # the hard reset validates each camera twice and observes once: all unread unless ``read``
            with self.frames.only_if(read):
                obs = self._inner.reset()
            self.frames.last_rendered = read
            self.last_obs = obs
            return obs
        with self.frames.only_if(not self.frames.skip_reset_renders):
            self._inner.reset()
        for hook in self.hooks:
            hook.sample(self._rng)
        for hook in self.hooks:
            hook.apply_model(self._inner)
        for hook in self.hooks:
            hook.apply_state(self._inner)
        self.last_obs = self._observe(read)
        return self.last_obs

    def set_init_state(self, init_state):
        self.frames.restart()
        self._inner.set_state(init_state)
        self._inner.sim.forward()
        for hook in self.hooks:
            hook.apply_state(self._inner)
        self.last_obs = self._observe(self._reads("init_state"))
        return self.last_obs

    def step(self, action):
        with self.frames.step(self._inner.env):
            out = self._inner.step(action)
        self.last_obs = out[0]
        return out

    def hook_params(self) -> dict[str, dict]:
        """``{hook class name: params}`` for the current episode."""
        return {type(h).__name__: dict(h.params) for h in self.hooks if h.params}
