"""A tiny LIBERO-schema TorchRL env for harness tests (no simulator).

Behaviour is driven by ``EvalTask.options``: ``succeed_at`` (step index of
success), ``raise_at`` (raise in step), ``die_at`` (hard-kill the process in
step, like a simulator segfault), ``sleep`` (seconds per step), ``image_size``
(add a uint8 agent-view image, so that videos can be written).
"""
import os
import signal
import time

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

POLICY_CALLS = []
#: (env options, actions sent to env.step) of the envs built by policy_env_fn in this process
POLICY_ENV_LOG = []


class FakeLiberoEnv(EnvBase):
    def __init__(self, succeed_at=None, raise_at=None, die_at=None, sleep=0.0, max_episode_steps=30, instruction="do it",
                 image_size=None, wrist=False, actions=None):
        super().__init__()
        self.image_size, self.wrist, self.actions = image_size, wrist, actions
        self.succeed_at, self.raise_at, self.die_at, self.sleep = succeed_at, raise_at, die_at, sleep
        self.max_episode_steps = max_episode_steps
        self.instruction = instruction
        observation = {"state": Unbounded(shape=(8,))}
        if image_size:
            observation["image"] = Bounded(0, 255, shape=(3, image_size, image_size), dtype=torch.uint8)
            if wrist:
                observation["wrist_image"] = Bounded(0, 255, shape=(3, image_size, image_size), dtype=torch.uint8)
        self.observation_spec = Composite(
            observation=Composite(**observation),
            language_instruction=NonTensor(shape=(), example_data=instruction),
            success=Categorical(2, dtype=torch.bool, shape=(1,)),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(7,))
        self.reward_spec = Unbounded(shape=(1,))
        self._t = 0

    def _obs(self, success):
        observation = {"state": torch.full((8,), float(self._t))}
        if self.image_size:
            observation["image"] = torch.full((3, self.image_size, self.image_size), self._t % 256, dtype=torch.uint8)
            if self.wrist:
                observation["wrist_image"] = torch.full_like(observation["image"], (7 * self._t) % 256)
        return TensorDict({
            "observation": observation,
            "language_instruction": self.instruction,
            "success": torch.tensor([success]),
        }, [])

    def _reset(self, td=None, **kwargs):
        self._t = 0
        out = self._obs(False)
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, td):
        if td["action"].shape != (7,):
            raise RuntimeError(f"bad action shape {tuple(td['action'].shape)}")
        if self.actions is not None:
            self.actions.append(td["action"].clone())
        self._t += 1
        time.sleep(self.sleep)
        if self.raise_at is not None and self._t >= self.raise_at:
            raise RuntimeError("simulated simulator failure")
        if self.die_at is not None and self._t >= self.die_at:
            os.kill(os.getpid(), signal.SIGKILL)
        success = self.succeed_at is not None and self._t >= self.succeed_at
        truncated = self._t >= self.max_episode_steps and not success
        out = self._obs(success)
        out["reward"] = torch.tensor([float(success)])
        out["terminated"] = torch.tensor([success])
        out["truncated"] = torch.tensor([truncated])
        out["done"] = torch.tensor([success or truncated])
        return out

    def _set_seed(self, seed):
        pass


def fake_env_fn(task, **env_options):
    return FakeLiberoEnv(**{**env_options, **task.options})


def cli_env_fn(task, **env_options):
    """For CLI tests: ignores the LIBERO env options; the outcome follows the task and init state.

    ``max_steps`` (an int) caps the episode, so a changed ``--max-steps`` changes the setup.
    """
    limit = env_options.get("max_steps")
    steps = limit if isinstance(limit, int) else 30
    succeed = (task.task_id + task.episode) % 2 == 0
    return FakeLiberoEnv(succeed_at=3 if succeed else None, max_episode_steps=steps, **task.options)


def crashing_env_fn(task, **env_options):
    """Every env build fails (a broken simulator install)."""
    raise RuntimeError("simulated env build failure")


def failing_policy_factory():
    """A policy factory that fails in the worker (a missing checkpoint, a bad config)."""
    raise FileNotFoundError("simulated missing checkpoint /nonexistent/ckpt.pt")


def unseeded_policy_factory():
    """A factory whose weights differ at every call (an untrained model initialised without a seed)."""
    from nowwam.eval import ConstantChunkPolicy

    return ConstantChunkPolicy(torch.rand(7) * 2 - 1)


def folder_policy_64px_factory():
    """A policy as a 64-px policy folder loads it: a recipe with its image size and gripper convention."""
    from nowwam.eval import ConstantChunkPolicy

    policy = ConstantChunkPolicy()
    policy.recipe = {"data.image_size": 64, "data.gripper": "pm1"}
    return policy


def folder_policy_no_gripper_factory():
    """A policy folder's policy whose training data fit no gripper convention."""
    policy = folder_policy_64px_factory()
    policy.recipe = {**policy.recipe, "data.gripper": None}
    return policy


def policy_env_fn(task, **env_options):
    """For policy-folder CLI tests: both cameras at the ``image_size`` the harness asks for, 6-step episodes.

    Logs the options and every action it receives in :data:`POLICY_ENV_LOG` (this process only).
    """
    actions = []
    POLICY_ENV_LOG.append((dict(env_options), actions))
    return FakeLiberoEnv(max_episode_steps=6, image_size=env_options["image_size"], wrist=True, actions=actions)
