"""The gripper convention of a dataset, and the command the simulator gets.

Datasets disagree on how they store the gripper (the last action dim of the
LIBERO 7-dim ``OSC_POSE`` action):

* ``"pm1"``: ``-1`` = open, ``+1`` = close, the simulator's own convention.
  The LeRobot LIBERO sets in the physical-intelligence layout (``actions``)
  and nowwam's scripted demonstrations store it.
* ``"unit"``: ``[0, 1]`` with ``1`` = open, ``0`` = closed. The authors' and
  Fast-WAM's re-rendered sets store it; their evaluation sends
  ``sign(-(2a - 1))`` to the simulator.

A policy predicts actions in its training data's convention, so the
convention travels with it (``policy.json``) and evaluation maps the
predicted gripper back with :class:`GripperToEnv` before ``env.step``: the
simulator always gets exactly ``-1`` (open) or ``+1`` (close). Ties
(``0`` in ``pm1``, ``0.5`` in ``unit``) go to *open*.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey

from nowwam.keys import ACTION_CHUNK_KEY, ACTION_KEY

__all__ = [
    "GRIPPER_CONVENTIONS",
    "GripperToEnv",
    "convert_gripper",
    "gripper_to_env",
    "infer_gripper_convention",
    "check_gripper_convention",
    "NoGripperConventionError",
    "with_gripper_convention",
]

#: convention -> description (used in messages and ``--help``).
GRIPPER_CONVENTIONS: dict[str, str] = {
    "pm1": "-1 open / +1 close (simulator convention; physical-intelligence LeRobot LIBERO)",
    "unit": "[0, 1] with 1 open / 0 closed (authors' and Fast-WAM's sets; evaluation sends sign(-(2a - 1)))",
}

_TOL = 1e-3


class NoGripperConventionError(ValueError):
    """The stored gripper values fit neither convention (e.g. an SO-101 set storing the gripper in degrees).

    With ``gripper="auto"`` the conversion records *no convention* (and warns)
    instead of failing; a LIBERO evaluation then refuses the policy by name.
    """


def check_gripper_convention(convention: str) -> str:
    """Return ``convention`` if known, else raise naming the known ones.

    Examples:
        >>> check_gripper_convention("unit")
        'unit'
    """
    if convention not in GRIPPER_CONVENTIONS:
        raise ValueError(f"unknown gripper convention {convention!r}; expected one of {sorted(GRIPPER_CONVENTIONS)} "
                         f"({'; '.join(f'{k}: {v}' for k, v in GRIPPER_CONVENTIONS.items())}).")
    return convention


def infer_gripper_convention(low: float, high: float, where: str = "dataset") -> str:
    """Infer the convention from the smallest and largest stored gripper value.

    A negative minimum means ``"pm1"``; values inside ``[0, 1]`` with a zero
    (or anything strictly between 0 and 1) mean ``"unit"``. A gripper that
    only ever holds ``1`` (or values outside ``[-1, 1]``) cannot be told
    apart, and the error says how to declare it.

    Examples:
        >>> infer_gripper_convention(-1.0, 1.0), infer_gripper_convention(0.0, 1.0)
        ('pm1', 'unit')
        >>> infer_gripper_convention(0.16, 39.6)  # an SO-101 gripper in degrees  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        nowwam.data.gripper.NoGripperConventionError: dataset: gripper action values span [0.16, 39.6], outside [-1, 1]...
    """
    low, high = float(low), float(high)
    if low < -1 - _TOL or high > 1 + _TOL:
        raise NoGripperConventionError(f"{where}: gripper action values span [{low:g}, {high:g}], outside [-1, 1]: neither the 'pm1' "
                         "nor the 'unit' convention; check the action's gripper dim (gripper_index) or the key map, or pass "
                         "gripper='none' (--gripper none) for actions without a LIBERO gripper.")
    if low < -_TOL:
        return "pm1"
    if low < 1 - _TOL:
        return "unit"
    raise ValueError(f"{where}: the gripper action only holds {low:g}..{high:g}, which reads the same in both conventions; "
                     "declare it (gripper='pm1' or 'unit', --gripper on the command line).")


def convert_gripper(x: torch.Tensor, source: str, target: str) -> torch.Tensor:
    """Map gripper values between conventions (continuous, no binarising).

    ``pm1 = 1 - 2 * unit`` (so unit 1 / open -> -1 / open).

    Examples:
        >>> convert_gripper(torch.tensor([0.0, 1.0]), "unit", "pm1").tolist()
        [1.0, -1.0]
    """
    check_gripper_convention(source)
    check_gripper_convention(target)
    if source == target:
        return x
    if source == "unit":
        return 1.0 - 2.0 * x
    return (1.0 - x) / 2.0


def gripper_to_env(x: torch.Tensor, convention: str) -> torch.Tensor:
    """The simulator's command for predicted gripper values: exactly ``-1`` or ``+1``.

    ``pm1``: ``+1`` where ``x > 0``; ``unit``: ``sign(-(2x - 1))``, i.e. ``+1``
    (close) where ``x < 0.5``; ties go to ``-1`` (open).

    Examples:
        >>> gripper_to_env(torch.tensor([-0.7, 0.2, 0.0]), "pm1").tolist()
        [-1.0, 1.0, -1.0]
        >>> gripper_to_env(torch.tensor([0.9, 0.1, 0.5]), "unit").tolist()
        [-1.0, 1.0, -1.0]
    """
    pm1 = convert_gripper(x, convention, "pm1")
    return torch.where(pm1 > 0, torch.ones_like(pm1), -torch.ones_like(pm1))


class GripperToEnv(TensorDictModuleBase):
    """Post-process a policy's actions for the simulator: map + binarise the gripper.

    Chained after a policy (``TensorDictSequential(policy, GripperToEnv(...))``,
    see :func:`with_gripper_convention`), it rewrites the
    gripper dim of every key in ``action_keys`` (by default the predicted
    chunk ``("vla_action", "chunk")``, before a
    :class:`~torchrl.modules.MultiStepActorWrapper` hands it out step by step,
    and the single ``"action"`` where the policy writes one)
    to exactly ``-1`` / ``+1`` in the simulator's convention. Other dims are
    left untouched.

    Args:
        convention: the training data's convention, ``"pm1"`` or ``"unit"``.
        gripper_index: the gripper's position in the action's last dim.
        action_keys: keys to rewrite (missing keys are skipped).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"vla_action": {"chunk": torch.tensor([[[0.5, 0.9], [0.25, 0.1]]])}}, [1])
        >>> GripperToEnv("unit")(td)["vla_action", "chunk"].tolist()
        [[[0.5, -1.0], [0.25, 1.0]]]
    """

    def __init__(self, convention: str, *, gripper_index: int = -1,
                 action_keys: Sequence[NestedKey] = (ACTION_CHUNK_KEY, ACTION_KEY)) -> None:
        super().__init__()
        self.convention = check_gripper_convention(convention)
        self.gripper_index = int(gripper_index)
        self.in_keys = list(action_keys)
        self.out_keys = list(action_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key in self.in_keys:
            action = tensordict.get(key, None)
            if action is None:
                continue
            if not -action.shape[-1] <= self.gripper_index < action.shape[-1]:
                raise IndexError(f"GripperToEnv: gripper_index {self.gripper_index} outside the last dim of {key!r} "
                                 f"(shape {tuple(action.shape)}).")
            action = action.clone()
            action[..., self.gripper_index] = gripper_to_env(action[..., self.gripper_index], self.convention)
            tensordict.set(key, action)
        return tensordict

    def extra_repr(self) -> str:
        return f"convention={self.convention!r}, gripper_index={self.gripper_index}, keys={self.in_keys}"


def with_gripper_convention(policy: TensorDictModuleBase, convention: str | None,
                            gripper_index: int = -1) -> TensorDictModuleBase:
    """Chain :class:`GripperToEnv` after ``policy`` (``None``: ``policy`` unchanged).

    The policy predicts the gripper in its training data's convention; the
    simulator must get exactly ``-1`` (open) / ``+1`` (close). It lives here,
    beside :class:`GripperToEnv`, so that training (the policy loaders) and
    evaluation both reach it without importing each other.

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> chunk = torch.zeros(1, 2, 7); chunk[..., -1] = 0.9          # "open" in the [0, 1] convention
        >>> policy = TensorDictModule(lambda s: chunk.expand(s.shape[0], 2, 7), ["state"], [("vla_action", "chunk")])
        >>> p = with_gripper_convention(policy, "unit")
        >>> p(TensorDict({"state": torch.zeros(1, 8)}, [1]))["vla_action", "chunk"][0, :, -1].tolist()
        [-1.0, -1.0]
    """
    if convention is None:
        return policy
    return TensorDictSequential(policy, GripperToEnv(convention, gripper_index=gripper_index))
