"""Render camera frames only at the steps whose observation someone reads.

A chunked policy (NowWAM: chunk 16, execute 12) reads the observation once
every ``execute`` steps, yet robosuite renders every camera at every control
step, and at 64 px that rendering is most of an episode's wall time.
:class:`FrameGate` sits between robosuite's camera sensors and the renderer
(it wraps the simulator's ``render``, re-installed on every new ``MjSim`` of a
hard reset): on a step whose frame will not be read it hands the sensor a
black frame of the same shape and dtype instead of rendering. Physics,
controllers, the success check, robosuite's observables and their sampling
clocks are untouched (every sensor still runs), so the frames that are
rendered are bit-identical to those of an always-rendering env.

A reset renders only what the policy reads as well: LIBERO's hard reset
validates every camera sensor twice (a new observable, then
``modify_observable``) and observes once, and setting the init state observes
twice; none of those frames is read when settle steps or an init state follow,
so :class:`~nowwam.envs.HookedSimEnv` runs them with the gate closed and opens
it for the one observation that is read (2 renders per reset for two
cameras; see docs/benchmarks.md).

The schedule is counted in simulator steps since the last reset / init state:
``settle_steps`` no-op steps, then policy steps. Policy step ``k``'s
observation (``k = 0`` is the reset observation) is read when
``k % read_every == 0``, which is what
:class:`~torchrl.modules.MultiStepActorWrapper` does with
``replan_interval=read_every``. :attr:`FrameGate.last_rendered` says whether
the latest observation was rendered, so a harness can check at every policy
call that it never reads a black frame (see :mod:`nowwam.eval.runner`).
"""
from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

import numpy as np

__all__ = ["FrameGate", "needs_frame_stream", "schedule_frame_reads"]

class _GatedRender:
    """``MjSim.render`` that renders only while its gate is open (a black frame of the asked shape otherwise)."""

    def __init__(self, render, gate: FrameGate):
        self.render, self.gate = render, gate

    def __call__(self, width=None, height=None, *, depth=False, segmentation=False, **kwargs):
        if self.gate.open:
            self.gate.rendered += 1
            start = time.process_time()  # CPU time, GL driver threads included (benchmarks/env.py splits a step with it)
            try:
                return self.render(width, height, depth=depth, segmentation=segmentation, **kwargs)
            finally:
                self.gate.render_cpu_s += time.process_time() - start
        self.gate.skipped += 1
        rgb = np.zeros((height, width, 2), np.int32) if segmentation else np.zeros((height, width, 3), np.uint8)
        return (rgb, np.zeros((height, width), np.float32)) if depth else rgb


class FrameGate:
    """Decides, step by step, whether robosuite renders the cameras.

    ``mode="always"`` (the default) renders every step, like a plain LIBERO
    env. :meth:`schedule` switches to render-only-when-read.

    Examples:
        >>> gate = FrameGate()
        >>> gate.schedule(read_every=3, settle_steps=2)
        >>> gate.restart()
        >>> [gate.will_render(n) for n in range(1, 10)]  # sim steps 1..9 after reset
        [False, True, False, False, True, False, False, True, False]
    """

    def __init__(self) -> None:
        self.mode = "always"
        self.read_every: int | None = None
        self.settle_steps = 0
        self.open = True
        self.steps = 0  # simulator steps since the last reset / init state
        self.last_rendered = True
        self.skipped = 0  # camera renders skipped (for benchmarks and tests)
        self.rendered = 0  # camera renders done
        self.render_cpu_s = 0.0  # process CPU seconds spent in those renders
        #: skip the renders of a reset that nobody reads (``False``: render them, the old behaviour)
        self.skip_reset_renders = True

    def schedule(self, read_every: int | None, settle_steps: int = 0) -> None:
        """Render only the observations a policy reading every ``read_every`` steps sees.

        Args:
            read_every: policy steps between reads; ``None`` or 1: render every step.
            settle_steps: no-op steps the env runs after each reset before the
                first policy observation.
        """
        if read_every is not None and int(read_every) < 1:
            raise ValueError(f"read_every must be >= 1 or None, got {read_every}")
        if int(settle_steps) < 0:
            raise ValueError(f"settle_steps must be >= 0, got {settle_steps}")
        every = None if read_every is None or int(read_every) == 1 else int(read_every)
        self.mode = "always" if every is None else "on_read"
        self.read_every, self.settle_steps = every, int(settle_steps)

    def restart(self) -> None:
        """A reset or an init state: the next frame is policy step 0's (or a settle step's)."""
        self.steps = 0
        self.last_rendered = True

    def will_render(self, sim_step: int) -> bool:
        """Whether simulator step ``sim_step`` (1-based since the restart) renders."""
        if self.mode == "always":
            return True
        policy_step = sim_step - self.settle_steps
        return policy_step >= 0 and policy_step % self.read_every == 0

    @contextlib.contextmanager
    def step(self, robosuite_env) -> Iterator[None]:
        """Context of one simulator step of ``robosuite_env``: open or close the gate for it."""
        self.attach(robosuite_env)
        self.steps += 1
        render = self.will_render(self.steps)
        with self.only_if(render):
            yield
        self.last_rendered = render

    @contextlib.contextmanager
    def only_if(self, render: bool) -> Iterator[None]:
        """Render inside this context only if ``render`` (the gate must be attached)."""
        before, self.open = self.open, bool(render) and self.open
        try:
            yield
        finally:
            self.open = before

    def attach(self, robosuite_env) -> None:
        """Gate the renders of ``robosuite_env``'s simulator, now and after every hard reset (idempotent)."""
        initialize = robosuite_env._initialize_sim
        if getattr(initialize, "_frame_gate", None) is not self:
            def gated_initialize(*args, **kwargs):
                out = initialize(*args, **kwargs)
                self._gate_sim(robosuite_env.sim)
                return out

            gated_initialize._frame_gate = self
            robosuite_env._initialize_sim = gated_initialize  # a hard reset builds a new MjSim
        self._gate_sim(robosuite_env.sim)

    def _gate_sim(self, sim) -> None:
        render = sim.render
        if not (isinstance(render, _GatedRender) and render.gate is self):
            sim.render = _GatedRender(render, self)


def schedule_frame_reads(env, read_every: int | None) -> bool:
    """Make a LIBERO / LIBERO-Plus env render only every ``read_every``-th policy observation.

    Falls back to rendering every step (and returns ``False``) when ``env``
    has no :class:`~nowwam.envs.HookedSimEnv` inside, or when something needs
    every frame (see :func:`needs_frame_stream`).

    Args:
        env: an env from :func:`~nowwam.envs.make_libero_env` /
            :func:`~nowwam.envs.make_liberoplus_env` (possibly transformed further).
        read_every: policy steps between observation reads (``None``: all).

    Returns:
        Whether render-only-when-read is on.
    """
    base = getattr(env, "base_env", env)
    sim = getattr(base, "sim_env", None)
    gate = getattr(sim, "frames", None)
    if not isinstance(gate, FrameGate):
        return False
    gate.schedule(None if needs_frame_stream(env) else read_every, settle_steps=int(getattr(base, "settle_steps", 0)))
    return gate.mode == "on_read"


def needs_frame_stream(env) -> bool:
    """Whether something in ``env`` must see every rendered frame, so that skipping renders would change results.

    True when a sim hook or a transform declares ``needs_frame_stream = True``,
    when the :class:`~nowwam.envs.HookedSimEnv` post-processes every raw
    observation (``obs_postprocess``), or when the simulator applies its own
    per-frame sensor noise (LIBERO-Plus ``noise`` tasks: drawn from NumPy's
    global RNG at every step, so it must keep running on real frames for the
    later frames to match).
    """
    base = getattr(env, "base_env", env)
    sim = getattr(base, "sim_env", None)
    transforms = list(getattr(env, "transform", ()) or ()) if hasattr(env, "transform") else []
    return (
        any(getattr(h, "needs_frame_stream", False) for h in getattr(sim, "hooks", ()))
        or any(getattr(t, "needs_frame_stream", False) for t in _flatten(transforms))
        or getattr(sim, "_obs_postprocess", None) is not None
        or bool(getattr(getattr(sim, "inner", None), "noise", 0))
    )


def _flatten(transforms):
    for t in transforms:
        inner = getattr(t, "transforms", None)
        if inner is not None and t is not inner:
            yield from _flatten(list(inner))
        else:
            yield t
