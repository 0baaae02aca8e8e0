"""Real LIBERO tasks through make_libero_env (slow: MuJoCo rendering on CPU)."""
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

pytest.importorskip("libero")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from nowwam.envs import RenderOptions, make_libero_env, resize_uint8, step_limit  # noqa: E402
from nowwam.envs.paths import MissingAssetsError, configure_libero_paths, default_libero_paths  # noqa: E402

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def env():
    env = make_libero_env(
        "libero_spatial", 0, image_size=32, render_size=64, settle_steps=2, max_steps=4,
        render=RenderOptions(reflections=False), seed=0,
    )
    yield env
    env.close()


def test_check_env_specs(env):
    check_env_specs(env)


def test_observation_pipeline_matches_raw_simulator(env):
    from robosuite.utils.transform_utils import quat2axisangle

    td = env.reset()
    assert td["observation", "image"].shape == (3, 32, 32) and td["observation", "image"].dtype == torch.uint8
    assert td["observation", "wrist_image"].shape == (3, 32, 32)
    assert td["language_instruction"] == "pick up the black bowl between the plate and the ramekin and place it on the plate"
    # the raw robosuite observation the pipeline started from
    raw = env.base_env.sim_env.last_obs
    expected_state = np.concatenate([raw["robot0_eef_pos"], quat2axisangle(raw["robot0_eef_quat"]), raw["robot0_gripper_qpos"]])
    torch.testing.assert_close(td["observation", "state"], torch.as_tensor(expected_state, dtype=torch.float32))
    for key, cam in (("image", "agentview"), ("wrist_image", "robot0_eye_in_hand")):
        frame = raw[f"{cam}_image"][::-1, ::-1]  # 180 degree rotation
        expected = resize_uint8(torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1), (32, 32))
        assert torch.equal(td["observation", key], expected), key
        # the rotation matters: the unrotated frame does not match
        unrotated = resize_uint8(torch.from_numpy(np.ascontiguousarray(raw[f"{cam}_image"])).permute(2, 0, 1), (32, 32))
        assert not torch.equal(td["observation", key], unrotated)


def test_render_options_survive_hard_reset(env):
    import mujoco

    env.reset()
    flags = env.base_env.sim_env.inner.sim._render_context_offscreen.scn.flags
    assert flags[mujoco.mjtRndFlag.mjRND_REFLECTION] == 0
    assert flags[mujoco.mjtRndFlag.mjRND_SHADOW] == 1


def test_step_limit_truncates_and_settle_action(env):
    base = env.base_env
    assert base.settle_steps == 2 and base._dummy_action[-1] == -1.0 and not base._dummy_action[:-1].any()
    rollout = env.rollout(50, break_when_any_done=True)
    assert rollout.shape[-1] == 4
    assert rollout["next", "truncated"][-1].item() and not rollout["next", "terminated"].any()


def test_step_limits_tables():
    assert [step_limit(s) for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")] == [220, 280, 300, 520]
    assert step_limit("libero_10", "long") == 700 and step_limit("libero_goal", "long") == 400
    with pytest.raises(ValueError, match="protocol"):
        step_limit("libero_10", "nope")
    # the old name still works, says so, and means "long"
    with pytest.warns(FutureWarning, match="'authors' is a deprecated name; use 'long'"):
        assert step_limit("libero_10", "authors") == 700


def test_asset_setting_validates_and_redirects(tmp_path):
    with pytest.raises(FileNotFoundError, match="assets"):
        configure_libero_paths(assets=tmp_path / "nope")
    # another distribution's asset tree (here: a symlink to the installed one) is what LIBERO loads
    alt = tmp_path / "alt_assets"
    alt.symlink_to(default_libero_paths()["assets"])
    code = (
        "from nowwam.envs.paths import configure_libero_paths; import sys;"
        f"configure_libero_paths(assets={str(alt)!r});"
        "from libero.libero import get_libero_path;"
        "import libero.libero.envs.objects.google_scanned_objects as g;"
        "print(get_libero_path('assets')); print(g.absolute_path)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "HOME": str(tmp_path)})
    assert out.returncode == 0, out.stderr[-2000:]
    lines = out.stdout.strip().splitlines()[-2:]
    assert lines == [str(alt.resolve()), str(alt.resolve())]


def test_missing_assets_error_names_file_and_setting(tmp_path):
    code = (
        "from nowwam.envs import make_libero_env\n"
        "try:\n"
        f"    make_libero_env('libero_spatial', 0, image_size=16, render_size=16, assets={str(tmp_path)!r})\n"
        "except FileNotFoundError as err:\n"
        "    print(type(err).__name__); print(err)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180,
                         env={**os.environ, "HOME": str(tmp_path)})
    assert out.returncode == 0, out.stderr[-2000:]
    assert MissingAssetsError.__name__ in out.stdout
    assert "scenes/libero_tabletop_base_style.xml" in out.stdout and "NOWWAM_LIBERO_ASSETS" in out.stdout
