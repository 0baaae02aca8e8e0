"""Make an env ready for a chunk-executing policy, the TorchRL way.

TorchRL executes an action chunk with :class:`~torchrl.modules.MultiStepActorWrapper`, which needs
two things an env fresh from :func:`~nowwam.envs.make_libero_env` (or the LIBERO-Plus / RoboCasa
factories) does not have:

* an ``"is_init"`` entry, written by :class:`~torchrl.envs.InitTracker`, to know when to re-plan
  (without it: ``KeyError: No init key``);
* a batch dimension: on a batch-less env the wrapper selects the re-planning envs with a 0-dim
  boolean mask, which *adds* a dimension, so it dispatches ``[1, action_dim]`` actions and the
  simulator refuses them (robosuite: ``expected 7, got 1``). A batch of one (a reshape, no copy) is
  what a :class:`~torchrl.envs.SerialEnv` / :class:`~torchrl.envs.ParallelEnv` would give.

:func:`for_chunked_policy` adds both. It is what the evaluation harness uses, and what makes
``env.rollout``, ``Collector`` and ``MultiSyncCollector`` work on our envs (``docs/envs.md``,
"TorchRL patterns", has one example of each). A ``ParallelEnv`` is already batched: wrap it too,
for the ``InitTracker``.
"""
from __future__ import annotations

import torch
from collections.abc import Callable

from torchrl.envs import BatchSizeTransform, Compose, EnvBase, InitTracker, TransformedEnv

__all__ = ["for_chunked_policy", "for_chunked_policy_of"]


def _batch_of_one(data):
    return data.reshape(1)


def _has_transform(env: TransformedEnv, kind: type) -> bool:
    transform = env.transform
    return any(isinstance(t, kind) for t in (transform if isinstance(transform, Compose) else [transform]))


def for_chunked_policy(env: EnvBase) -> TransformedEnv:
    """``env`` with an ``InitTracker`` and, when it is unbatched, a batch dimension of one.

    Idempotent: calling it twice adds nothing the second time.

    Args:
        env: any TorchRL env (typically from ``make_libero_env``, ``make_liberoplus_env``,
            ``make_robocasa_env``, or a ``ParallelEnv`` of them).

    Returns:
        A :class:`~torchrl.envs.TransformedEnv` (``env`` itself when it already is one) whose
        ``batch_size`` is at least ``[1]`` and whose resets write ``"is_init"``.

    Examples:
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> env = for_chunked_policy(ToyVLAEnv(image_shape=(3, 8, 8), seed=0))
        >>> env.batch_size, "is_init" in env.reset().keys()
        (torch.Size([1]), True)
        >>> for_chunked_policy(env) is env
        True
    """
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    if env.batch_size == torch.Size([]):
        env.append_transform(BatchSizeTransform(reshape_fn=_batch_of_one))
    if not _has_transform(env, InitTracker):
        env.append_transform(InitTracker())
    return env


def for_chunked_policy_of(make_env: Callable[[], EnvBase]) -> TransformedEnv:
    """``for_chunked_policy(make_env())``: a picklable env factory for collectors' worker processes.

    Pass ``functools.partial(for_chunked_policy_of, make_env)`` where a collector wants a
    factory (``MultiSyncCollector``, ``ParallelEnv``); a lambda does not survive ``spawn``.

    Examples:
        >>> import functools
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> factory = functools.partial(for_chunked_policy_of, functools.partial(ToyVLAEnv, image_shape=(3, 8, 8)))
        >>> factory().batch_size
        torch.Size([1])
    """
    return for_chunked_policy(make_env())
