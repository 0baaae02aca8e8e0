"""What a policy must agree on with the benchmark's envs before any episode runs.

:class:`PolicyCheck` holds the two refusals and runs wherever the policy is
built: in the evaluating process, or in each worker process right after its
``policy_fn()`` (:class:`~nowwam.eval.workers.WorkerPool`), so that
``--workers N`` refuses the same policies, with the same message, as an
in-process run.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

__all__ = ["PolicyCheck", "policy_image_size"]


def policy_image_size(policy: Any) -> int | None:
    """The side of the images ``policy`` reads: its recipe's, else its image encoder module's (``None``: unknown)."""
    recipe = getattr(policy, "recipe", None)
    if isinstance(recipe, Mapping) and recipe.get("data.image_size") is not None:
        return int(recipe["data.image_size"])
    from nowwam.modules.encoders.image import LatentEncoderModule

    sizes = {int(m.size) for m in policy.modules() if isinstance(m, LatentEncoderModule)} \
        if isinstance(policy, torch.nn.Module) else set()
    return sizes.pop() if len(sizes) == 1 else None


@dataclass(frozen=True)
class PolicyCheck:
    """Refuse a policy the benchmarks' envs would feed wrongly (picklable: it travels to the workers).

    Args:
        benchmarks: the benchmark names of the episodes to run.
        builds_default_envs: the envs come from :func:`~nowwam.eval.tasks.make_task_env`, so an
            ``env_options`` without ``image_size`` builds the benchmark's default size; a custom
            ``env_fn`` without the option is the caller's business.
        env_options: the options every env is built with.

    Raises (when called with a policy):
        ValueError: the policy records no gripper convention on a benchmark whose simulator takes
            LIBERO's -1 / +1, or it reads images of another size than the envs are built at (its
            encoder would resize them silently).

    Examples:
        >>> check = PolicyCheck(("libero",), True, {"image_size": 224})
        >>> check(torch.nn.Linear(1, 1))  # no recipe, no image encoder: nothing to check
        >>> class Folder(torch.nn.Module):
        ...     recipe = {"data.image_size": 64, "data.gripper": "pm1"}
        >>> check(Folder())
        Traceback (most recent call last):
        ...
        ValueError: evaluate: the policy reads 64-px images but the libero envs are built at 224 px (env_options image_size=224); pass env_options image_size=64 (and a render size) instead of letting it resize
    """

    benchmarks: tuple[str, ...]
    builds_default_envs: bool
    env_options: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, tasks: Iterable[Any], env_fn: Callable, env_options: Mapping[str, Any] | None) -> PolicyCheck:
        """The check of an evaluation of ``tasks`` with envs from ``env_fn(task, **env_options)``."""
        from nowwam.eval.tasks import make_task_env

        return cls(tuple(sorted({t.benchmark for t in tasks})), env_fn is make_task_env, dict(env_options or {}))

    def __call__(self, policy: Any) -> None:
        self.check_gripper_convention(policy)
        self.check_image_size(policy)

    def _known(self):
        from nowwam.eval.benchmarks import BENCHMARKS

        return [BENCHMARKS[name] for name in self.benchmarks if name in BENCHMARKS]

    def check_gripper_convention(self, policy: Any) -> None:
        """Refuse a policy folder's policy that records no gripper convention on a LIBERO simulator.

        A policy trained on data whose gripper fits neither convention (``gripper="auto"`` on, e.g., an
        SO-101 set in degrees) would send unmapped values to the simulator's gripper. Policies that do
        not come from a policy folder (no ``recipe``) pass.
        """
        recipe = getattr(policy, "recipe", None)
        if not isinstance(recipe, Mapping) or "data.gripper" not in recipe or recipe["data.gripper"] is not None:
            return
        names = [b.name for b in self._known() if b.libero_gripper]  # simulators taking -1 open / +1 close
        if names:
            raise ValueError(
                f"evaluate: the policy records no gripper convention (policy.json 'gripper': null; its training "
                f"data's gripper fit neither 'pm1' nor 'unit'), so its gripper dim cannot be mapped to the "
                f"{'/'.join(names)} simulator's -1 / +1; train on data with a LIBERO gripper, or declare it "
                "(--gripper pm1 | unit).")

    def check_image_size(self, policy: Any) -> None:
        """Refuse a policy reading images of one size on envs built at another."""
        wanted = policy_image_size(policy)
        if wanted is None:
            return
        for bench in self._known():
            built = self.env_options.get("image_size", bench.default_image_size if self.builds_default_envs else None)
            if built is not None and int(built) != wanted:
                raise ValueError(f"evaluate: the policy reads {wanted}-px images but the {bench.name} envs are built "
                                 f"at {built} px (env_options image_size={self.env_options.get('image_size')}); pass "
                                 f"env_options image_size={wanted} (and a render size) instead of letting it resize")
