"""Quaternion end-effector state -> the 8-dim LeRobot LIBERO state."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Composite, Unbounded
from torchrl.envs.transforms import Transform

from nowwam.keys import STATE_KEY

__all__ = ["EEFQuatToAxisAngle", "quat_xyzw_to_axis_angle"]


def quat_xyzw_to_axis_angle(quat: torch.Tensor) -> torch.Tensor:
    """Robosuite's ``quat2axisangle`` in torch (``xyzw`` -> axis * angle).

    Matches ``robosuite.utils.transform_utils.quat2axisangle``, which produced
    the ``state`` of the LeRobot LIBERO datasets: ``w`` is clipped to [-1, 1]
    and a (near-)identity rotation maps to zeros.

    Args:
        quat: ``[..., 4]`` quaternions, scalar last.

    Returns:
        ``[..., 3]`` axis-angle vectors.

    Examples:
        >>> import math
        >>> q = torch.tensor([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
        >>> quat_xyzw_to_axis_angle(q)
        tensor([0.0000, 0.0000, 1.5708])
        >>> quat_xyzw_to_axis_angle(torch.tensor([0.0, 0.0, 0.0, 1.0]))
        tensor([0., 0., 0.])
    """
    if quat.shape[-1] != 4:
        raise ValueError(f"quaternion must have a trailing dim of 4 (xyzw), got shape {tuple(quat.shape)}")
    w = quat[..., 3].clamp(-1.0, 1.0)
    den = torch.sqrt((1.0 - w * w).clamp_min(0.0))
    small = den < 1e-6  # robosuite: math.isclose(den, 0.0) -> zero rotation
    scale = torch.where(small, torch.zeros_like(den), 2.0 * torch.acos(w) / torch.where(small, torch.ones_like(den), den))
    return quat[..., :3] * scale.unsqueeze(-1)


class EEFQuatToAxisAngle(Transform):
    """Turn ``[pos(3), quat xyzw(4), gripper(2)]`` into ``[pos, axis-angle, gripper]``.

    TorchRL's :class:`~torchrl.envs.LiberoEnv` concatenates
    ``robot0_eef_pos``, ``robot0_eef_quat`` and ``robot0_gripper_qpos`` into a
    9-dim state; the LeRobot LIBERO datasets (and hence the policy) use the
    8-dim axis-angle form.

    Args:
        in_key: the 9-dim state entry. Defaults to ``("observation", "state")``.
        out_key: where the 8-dim state goes. Defaults to ``in_key``.
        quat_slice: ``(start, stop)`` of the quaternion inside the state.

    Examples:
        >>> from tensordict import TensorDict
        >>> t = EEFQuatToAxisAngle()
        >>> td = TensorDict({"observation": {"state": torch.tensor([1.0, 2, 3, 0, 0, 0, 1, 0.04, -0.04])}})
        >>> t._call(td)["observation", "state"]
        tensor([ 1.0000,  2.0000,  3.0000,  0.0000,  0.0000,  0.0000,  0.0400, -0.0400])
    """

    def __init__(
        self,
        in_key: NestedKey = STATE_KEY,
        out_key: NestedKey | None = None,
        quat_slice: tuple[int, int] = (3, 7),
    ):
        out_key = in_key if out_key is None else out_key
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        if quat_slice[1] - quat_slice[0] != 4:
            raise ValueError(f"quat_slice must span 4 entries, got {quat_slice}")
        self.quat_slice = tuple(quat_slice)

    def _apply_transform(self, state: torch.Tensor) -> torch.Tensor:
        start, stop = self.quat_slice
        if state.shape[-1] < stop:
            raise ValueError(
                f"{self.in_keys[0]} has {state.shape[-1]} dims; expected >= {stop} "
                "(eef pos 3 + quat 4 + gripper 2 from LiberoEnv's default proprio_keys)"
            )
        return torch.cat([state[..., :start], quat_xyzw_to_axis_angle(state[..., start:stop]), state[..., stop:]], -1)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        spec = observation_spec[self.in_keys[0]]
        shape = (*spec.shape[:-1], spec.shape[-1] - 1)
        observation_spec[self.out_keys[0]] = Unbounded(shape=shape, dtype=spec.dtype, device=spec.device)
        return observation_spec
