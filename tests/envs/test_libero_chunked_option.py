"""make_libero_env(chunked=True) runs under TorchRL's MultiStepActorWrapper as returned; the plain env's
wrong-shape action names the fix instead of robosuite's "expected 7, got 1" (issue 10). Slow: LIBERO."""
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.modules import MultiStepActorWrapper

from nowwam.envs import make_libero_env
from nowwam.keys import STATE_KEY

SMALL = dict(image_size=32, render_size=32, settle_steps=1, max_steps=8, wrist=False)


def _chunk_policy(n_steps: int = 4) -> MultiStepActorWrapper:
    """A chunk-emitting actor (zero deltas, gripper open), executed by TorchRL's own wrapper."""
    def chunk(state):
        out = torch.zeros(*state.shape[:-1], n_steps, 7)
        out[..., -1] = -1.0
        return out

    return MultiStepActorWrapper(TensorDictModule(chunk, in_keys=[STATE_KEY], out_keys=["action"]), n_steps=n_steps)


@pytest.mark.slow
def test_the_chunked_env_runs_a_multistep_actor_as_returned():
    pytest.importorskip("libero")
    env = make_libero_env("libero_object", 0, chunked=True, **SMALL)
    try:
        assert env.batch_size == torch.Size([1])
        rollout = env.rollout(6, _chunk_policy())
        assert rollout["action"].shape == (1, 6, 7)
    finally:
        env.close()


@pytest.mark.slow
def test_a_batch_shaped_action_on_the_plain_env_names_for_chunked_policy():
    """What MultiStepActorWrapper dispatches on a batch-less env (a [1, 7] action) is refused by name."""
    pytest.importorskip("libero")
    env = make_libero_env("libero_object", 0, **SMALL)
    try:
        td = env.reset()
        td["action"] = torch.zeros(1, 7)
        with pytest.raises(ValueError, match=r"shape \(1, 7\), expected \(7,\).*for_chunked_policy.*chunked=True"):
            env.step(td)
    finally:
        env.close()
