"""for_chunked_policy: what MultiStepActorWrapper needs, added once, on any env (issue 24.1)."""
import torch
from torchrl.envs import InitTracker, StepCounter, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv

from nowwam.envs import for_chunked_policy


def test_a_batched_env_with_a_single_transform_gets_an_init_tracker_once():
    env = TransformedEnv(ToyVLAEnv(batch_size=[2], image_shape=(3, 8, 8), seed=0), StepCounter())
    env = for_chunked_policy(for_chunked_policy(env))
    assert env.batch_size == torch.Size([2])  # already batched: no reshape
    assert sum(isinstance(t, InitTracker) for t in env.transform) == 1
    assert env.reset()["is_init"].all()


def test_an_unbatched_env_gets_a_batch_of_one():
    env = for_chunked_policy(ToyVLAEnv(image_shape=(3, 8, 8), seed=0))
    assert env.batch_size == torch.Size([1]) and env.rollout(3)["action"].shape[:2] == (1, 3)
