"""Simulator perturbations on a real LIBERO task (slow)."""
import numpy as np
import pytest
import torch

pytest.importorskip("libero")

from nowwam.envs import make_libero_env  # noqa: E402
from nowwam.envs.perturbations._base import raw_model  # noqa: E402
from nowwam.envs.perturbations.background import BackgroundPerturbation, background_materials  # noqa: E402
from nowwam.envs.perturbations.camera import CameraPosePerturbation  # noqa: E402
from nowwam.envs.perturbations.layout import LayoutPerturbation  # noqa: E402
from nowwam.envs.perturbations.light import LightPerturbation  # noqa: E402
from nowwam.envs.perturbations.robot_init import RobotInitPerturbation  # noqa: E402

pytestmark = pytest.mark.slow
MODEL_FIELDS = ("cam_pos", "cam_quat", "light_dir", "light_diffuse", "light_castshadow", "mat_rgba", "mat_texid")


@pytest.fixture(scope="module")
def env():
    env = make_libero_env("libero_spatial", 0, image_size=None, render_size=48, settle_steps=0,
                          init_state_mode="fixed", max_steps=3)
    yield env
    env.close()


def _snapshot(env):
    inner = env.base_env.sim_env.inner
    model = raw_model(inner)
    obs = env.base_env.sim_env._observe()
    return {
        "model": {f: np.array(getattr(model, f), copy=True) for f in MODEL_FIELDS},
        "qpos": inner.sim.data.qpos.copy(),
        "agentview": obs["agentview_image"].copy(),
        "wrist": obs["robot0_eye_in_hand_image"].copy(),
    }


def _apply(env, hook, seed=0):
    env.reset()
    before = _snapshot(env)
    inner = env.base_env.sim_env.inner
    hook.sample(np.random.default_rng(seed))
    hook.apply_model(inner)
    hook.apply_state(inner)
    return before, _snapshot(env), inner


def _changed_fields(before, after):
    return {f for f in MODEL_FIELDS if not np.array_equal(before["model"][f], after["model"][f])}


def test_camera_pose_moves_agentview_only(env):
    hook = CameraPosePerturbation(yaw=30.0, tilt=15.0, distance_scale=1.3)
    before, after, inner = _apply(env, hook)
    cam = inner.sim.model.camera_name2id("agentview")
    pivot = np.array([0, 0, 0.8])
    d0 = np.linalg.norm(before["model"]["cam_pos"][cam] - pivot)
    d1 = np.linalg.norm(after["model"]["cam_pos"][cam] - pivot)
    assert d1 == pytest.approx(1.3 * d0)
    yaw0 = np.arctan2(*(before["model"]["cam_pos"][cam] - pivot)[[1, 0]])
    yaw1 = np.arctan2(*(after["model"]["cam_pos"][cam] - pivot)[[1, 0]])
    assert np.rad2deg(yaw1 - yaw0) == pytest.approx(30.0, abs=1e-6)
    assert _changed_fields(before, after) == {"cam_pos", "cam_quat"}
    others = [i for i in range(len(before["model"]["cam_pos"])) if i != cam]
    assert np.array_equal(before["model"]["cam_pos"][others], after["model"]["cam_pos"][others])
    assert np.array_equal(before["qpos"], after["qpos"])
    assert np.array_equal(before["wrist"], after["wrist"])
    assert np.abs(before["agentview"].astype(int) - after["agentview"]).mean() > 5


def test_robot_init_moves_joints_only(env):
    hook = RobotInitPerturbation(magnitude=0.3)
    before, after, inner = _apply(env, hook)
    robot = inner.env.robots[0]
    joints = robot._ref_joint_pos_indexes
    delta = after["qpos"][joints] - np.asarray(robot.init_qpos)
    assert np.linalg.norm(delta) == pytest.approx(0.3)
    np.testing.assert_allclose(delta / 0.3, hook.params["direction"])
    others = np.setdiff1d(np.arange(len(before["qpos"])), joints)
    assert np.array_equal(before["qpos"][others], after["qpos"][others])  # objects, gripper untouched
    assert not _changed_fields(before, after)
    assert np.abs(before["agentview"].astype(int) - after["agentview"]).mean() > 0.5


def test_light_changes_light_fields_only(env):
    hook = LightPerturbation(level=4, intensity=0.6, tilt_deg=25.0, shadows=True)
    before, after, _ = _apply(env, hook)
    assert {"light_dir", "light_diffuse"} <= _changed_fields(before, after) <= {"light_dir", "light_diffuse", "light_castshadow"}
    np.testing.assert_allclose(np.linalg.norm(after["model"]["light_dir"], axis=1), 1.0)
    angle = np.degrees(np.arccos(np.clip((before["model"]["light_dir"] * after["model"]["light_dir"]).sum(1), -1, 1)))
    assert np.all((angle > 15.0) & (angle <= 25.0 + 1e-6))  # 25 deg about a horizontal axis
    assert after["model"]["light_castshadow"].all()
    assert np.array_equal(before["qpos"], after["qpos"])
    assert before["agentview"].mean() > after["agentview"].mean()  # dimmer


def test_background_changes_scene_materials_only(env):
    hook = BackgroundPerturbation(level=5, rgba=(0.5, 0.9, 0.5, 1.0))
    before, after, inner = _apply(env, hook)
    mats = sorted({m for ms in background_materials(raw_model(inner)).values() for m in ms})
    assert mats, "the scene has table / floor / wall materials"
    changed_rows = np.where((before["model"]["mat_rgba"] != after["model"]["mat_rgba"]).any(1)
                            | (before["model"]["mat_texid"] != after["model"]["mat_texid"]).any(1))[0]
    assert set(changed_rows) <= set(mats) and len(changed_rows) > 0
    assert _changed_fields(before, after) <= {"mat_rgba", "mat_texid"}
    assert np.array_equal(before["qpos"], after["qpos"])
    assert np.abs(before["agentview"].astype(int) - after["agentview"]).mean() > 2


def test_layout_shifts_objects_only(env):
    hook = LayoutPerturbation(level=3)
    before, after, inner = _apply(env, hook)
    shifts = hook.params["shifts"]
    assert set(shifts) == set(inner.env.objects_dict)
    for name, (dx, dy) in shifts.items():
        start = inner.sim.model.get_joint_qpos_addr(inner.env.objects_dict[name].joints[-1])[0]
        np.testing.assert_allclose(after["qpos"][start:start + 2] - before["qpos"][start:start + 2], [dx, dy])
        assert after["qpos"][start + 2] == before["qpos"][start + 2]
        assert 0.03 <= np.hypot(dx, dy) <= 0.06 + 1e-9
    robot = inner.env.robots[0]
    assert np.array_equal(before["qpos"][robot._ref_joint_pos_indexes], after["qpos"][robot._ref_joint_pos_indexes])
    assert not _changed_fields(before, after)


def test_hooks_in_env_apply_before_first_frame(env):
    sim_env = env.base_env.sim_env
    hook = CameraPosePerturbation(yaw=-40.0, tilt=0.0, distance_scale=1.5)
    sim_env.hooks = [hook]
    try:
        td = env.reset()
        cam = sim_env.inner.sim.model.camera_name2id("agentview")
        np.testing.assert_allclose(raw_model(sim_env.inner).cam_pos[cam], hook.params["cam_pos"])
        frame = torch.from_numpy(np.ascontiguousarray(sim_env.last_obs["agentview_image"][::-1, ::-1])).permute(2, 0, 1)
        assert torch.equal(td["observation", "image"], frame)
        # a second reset (hard reset rebuilds the model) applies the same edit again, not twice
        env.reset()
        np.testing.assert_allclose(raw_model(sim_env.inner).cam_pos[cam], hook.params["cam_pos"])
    finally:
        sim_env.hooks = []


def test_distractors_add_installed_objects_on_the_table():
    from nowwam.envs.perturbations.distractors import Distractors

    spec = Distractors(n=2, seed=3)
    env = make_libero_env("libero_spatial", 0, image_size=None, render_size=48, settle_steps=2, max_steps=2,
                          distractors=spec, seed=0)
    try:
        td = env.reset()
        inner = env.base_env.sim_env.inner
        added = {k: v for k, v in spec.params["objects"].items()}
        assert set(added) <= set(inner.env.objects_dict)
        assert {"akita_black_bowl_1", "plate_1"} <= set(inner.env.objects_dict)  # the task's own objects stay
        table = inner.sim.data.body_xpos[inner.sim.model.body_name2id("table")]
        for name, region in zip(added, spec.params["positions"]):
            pos = inner.sim.data.body_xpos[inner.sim.model.body_name2id(inner.env.objects_dict[name].root_body)]
            assert pos[2] > table[2]  # on the table ...
            assert np.hypot(*(pos[:2] - table[:2] - np.asarray(region))) < 0.05  # ... in its new region
        assert td["language_instruction"] == "pick up the black bowl between the plate and the ramekin and place it on the plate"
        assert env.rollout(2)["next", "observation", "state"].shape == (2, 8)
    finally:
        env.close()
