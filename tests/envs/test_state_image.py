"""Fast tests of the observation transforms (no simulator)."""
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded

from nowwam.envs.image import ResizeImages, SideBySideImages, resize_uint8
from nowwam.envs.state import EEFQuatToAxisAngle, quat_xyzw_to_axis_angle


def _ref_quat2axisangle(q):
    # robosuite.utils.transform_utils.quat2axisangle, re-typed to avoid importing robosuite here
    q = list(q)
    q[3] = max(-1.0, min(1.0, q[3]))
    den = math.sqrt(1.0 - q[3] * q[3])
    if math.isclose(den, 0.0):
        return [0.0, 0.0, 0.0]
    return [x * 2.0 * math.acos(q[3]) / den for x in q[:3]]


def test_axis_angle_matches_robosuite_formula():
    torch.manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(64, 4, dtype=torch.float64), dim=-1)
    ours = quat_xyzw_to_axis_angle(q)
    ref = torch.tensor([_ref_quat2axisangle(x.tolist()) for x in q], dtype=torch.float64)
    torch.testing.assert_close(ours, ref)


def test_state_transform_shapes_and_spec():
    t = EEFQuatToAxisAngle()
    state = torch.tensor([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0, 0.04, -0.04])  # 180 deg about x
    out = t._call(TensorDict({"observation": {"state": state}}))["observation", "state"]
    torch.testing.assert_close(out, torch.tensor([0.1, 0.2, 0.3, math.pi, 0.0, 0.0, 0.04, -0.04]))
    spec = Composite(observation=Composite(state=Unbounded(shape=(9,))))
    assert t.transform_observation_spec(spec)["observation", "state"].shape == (8,)


def test_state_transform_rejects_short_state():
    with pytest.raises(ValueError, match="expected >= 7"):
        EEFQuatToAxisAngle()._call(TensorDict({"observation": {"state": torch.zeros(5)}}))


def test_resize_keeps_content_and_dtype():
    image = torch.zeros(3, 64, 64, dtype=torch.uint8)
    image[:, :32] = 200  # top half bright
    out = resize_uint8(image, (32, 32))
    assert out.dtype == torch.uint8 and out.shape == (3, 32, 32)
    assert (out[:, :15] == 200).all() and (out[:, 17:] == 0).all()
    with pytest.raises(TypeError, match="uint8"):
        resize_uint8(image.float(), (8, 8))


def test_resize_transform_spec_and_side_by_side():
    spec = Composite(observation=Composite(image=Unbounded(shape=(3, 64, 64), dtype=torch.uint8),
                                           wrist_image=Unbounded(shape=(3, 64, 64), dtype=torch.uint8)))
    spec = ResizeImages(16).transform_observation_spec(spec)
    assert spec["observation", "image"].shape == (3, 16, 16) == spec["observation", "wrist_image"].shape
    spec = SideBySideImages().transform_observation_spec(spec)
    assert spec["observation", "image_pair"].shape == (3, 16, 32)
    td = TensorDict({"observation": {"image": torch.zeros(3, 4, 4, dtype=torch.uint8),
                                     "wrist_image": torch.ones(3, 4, 4, dtype=torch.uint8)}})
    pair = SideBySideImages()._call(td)["observation", "image_pair"]
    assert (pair[..., :4] == 0).all() and (pair[..., 4:] == 1).all()
