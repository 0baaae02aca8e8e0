"""When render-only-when-read turns itself off (no simulator needed)."""
import types

import pytest

from nowwam.envs.frame_gate import FrameGate, schedule_frame_reads
from nowwam.envs.sim_hooks import HookedSimEnv, SimHook


class _StreamHook(SimHook):
    needs_frame_stream = True


def _env(sim):
    return types.SimpleNamespace(base_env=types.SimpleNamespace(sim_env=sim, settle_steps=2))


def test_schedule_turns_on_for_a_plain_sim():
    env = _env(HookedSimEnv(types.SimpleNamespace()))
    assert schedule_frame_reads(env, 12)
    gate = env.base_env.sim_env.frames
    assert gate.mode == "on_read" and gate.read_every == 12 and gate.settle_steps == 2


@pytest.mark.parametrize("sim", [
    HookedSimEnv(types.SimpleNamespace(), hooks=[_StreamHook()]),  # a hook that needs every frame
    HookedSimEnv(types.SimpleNamespace(), obs_postprocess=lambda obs: obs),  # per-frame post-processing
    HookedSimEnv(types.SimpleNamespace(noise=7)),  # LIBERO-Plus sensor noise inside the simulator's step
], ids=["hook", "postprocess", "liberoplus-noise"])
def test_frame_stream_consumers_keep_every_frame(sim):
    assert not schedule_frame_reads(_env(sim), 12)
    assert sim.frames.mode == "always" and all(sim.frames.will_render(n) for n in range(1, 30))


def test_no_gate_no_schedule_and_bad_values():
    assert not schedule_frame_reads(types.SimpleNamespace(base_env=types.SimpleNamespace()), 12)
    with pytest.raises(ValueError, match="read_every"):
        FrameGate().schedule(0)
    gate = FrameGate()
    gate.schedule(1)  # every step is read: nothing to skip
    assert gate.mode == "always"
