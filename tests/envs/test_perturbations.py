"""Each offline perturbation changes what it claims and nothing else."""
import pytest
import torch
from tensordict import TensorDict

from nowwam.envs.perturbations import build_perturbations
from nowwam.envs.perturbations.language import LanguagePerturbation
from nowwam.envs.perturbations.sensor_noise import NOISE_KINDS, SensorNoise, corrupt


def _scene(seed=0):
    g = torch.Generator().manual_seed(seed)
    image = (torch.rand(3, 64, 64, generator=g) * 255).to(torch.uint8)
    image[:, 20:40, 20:40] = 250  # an edge-rich square
    return image


def _hf(image):  # high-frequency energy
    x = image.float()
    return (x[..., 1:, :] - x[..., :-1, :]).abs().mean() + (x[..., 1:] - x[..., :-1]).abs().mean()


@pytest.mark.parametrize("kind", NOISE_KINDS)
def test_sensor_noise_changes_agent_view_only(kind):
    td = TensorDict({"observation": {"image": _scene(0), "wrist_image": _scene(1), "state": torch.arange(8.0)},
                     "language_instruction": "x"})
    before = td.clone()
    out = SensorNoise(kind, 6, seed=3)._call(td)
    assert not torch.equal(out["observation", "image"], before["observation", "image"])
    assert torch.equal(out["observation", "wrist_image"], before["observation", "wrist_image"])
    assert torch.equal(out["observation", "state"], before["observation", "state"])
    # seeded: same seed, same corruption
    again = SensorNoise(kind, 6, seed=3)._call(before.clone())
    assert torch.equal(again["observation", "image"], out["observation", "image"])


@pytest.mark.parametrize("kind", NOISE_KINDS)
def test_corruption_grows_with_severity(kind):
    # blur removes edges; fog scales them down by peak / (peak + strength)
    image = _scene()
    energies = [_hf(corrupt(image, kind, s, torch.Generator().manual_seed(0))).item() for s in (1, 5, 10)]
    assert energies[0] > energies[1] > energies[2] and energies[0] < _hf(image).item()


def test_sensor_noise_rejects_bad_options():
    with pytest.raises(ValueError, match="unknown sensor noise"):
        SensorNoise("rain", 3)
    with pytest.raises(ValueError, match="severity"):
        SensorNoise("fog", 11)


def test_language_substitution_changes_instruction_only():
    t = LanguagePerturbation({"pick up the bowl": ["lift the bowl", "grab the bowl"]}, seed=1)
    td = TensorDict({"language_instruction": "pick up the bowl", "observation": {"state": torch.ones(8)}})
    out = t._reset(td, td.clone())
    assert out["language_instruction"] in ("lift the bowl", "grab the bowl")
    assert torch.equal(out["observation", "state"], td["observation", "state"])
    step = t._call(TensorDict({"language_instruction": "pick up the bowl"}))
    assert step["language_instruction"] == out["language_instruction"]  # fixed for the episode
    with pytest.raises(KeyError, match="no rewrites"):
        t._reset(td, TensorDict({"language_instruction": "open the drawer"}))


def test_build_perturbations_from_specs():
    hooks, pixel, other = build_perturbations(
        [{"type": "camera", "level": 2}, {"type": "sensor_noise", "kind": "fog", "severity": 3},
         {"type": "language", "instructions": ["a"]}, {"type": "robot_init", "level": 1}], seed=4)
    assert [type(h).__name__ for h in hooks] == ["CameraPosePerturbation", "RobotInitPerturbation"]
    assert isinstance(pixel[0], SensorNoise) and isinstance(other[0], LanguagePerturbation)
    with pytest.raises(ValueError, match="unknown perturbation type"):
        build_perturbations([{"type": "weather"}])
