"""Real LIBERO-Plus tasks (slow): the rollouts (robot init, layout states), sensor noise, assets."""
import numpy as np
import pytest
import torch

pytest.importorskip("liberoplus")

from nowwam.envs.liberoplus import (  # noqa: E402
    liberoplus_protocol,
    make_liberoplus_env,
    missing_assets,
    runnable_tasks,
    task_instruction,
)
from nowwam.envs.paths import MissingAssetsError  # noqa: E402

pytestmark = pytest.mark.slow
SMALL = dict(image_size=32, render_size=64, settle_steps=1, max_steps=3)


def _first(category, suite="libero_spatial", **params):
    for task in liberoplus_protocol([suite], [category]):
        if all(task.params.get(k) == v for k, v in params.items()):
            return task
    raise LookupError(category)


@pytest.mark.parametrize("rollout", ["stored_state", "perturbed_robot"])
def test_robot_init_task_start_follows_the_rollout(rollout):
    task = _first("robot")
    env = make_liberoplus_env(task.suite, task, rollout=rollout, **SMALL)
    try:
        td = env.reset()
        assert td["language_instruction"] == task_instruction(task) and "initstate" not in td["language_instruction"]
        assert env.base_env.episode_record_fields()["liberoplus_rollout"] == rollout
        inner = env.base_env.sim_env.inner
        robot = inner.env.robots[0]
        joints = inner.sim.data.qpos[robot._ref_joint_pos_indexes].copy()
        perturbed = np.asarray(robot.init_qpos)
        base_state = env.base_env.init_states[0]
        base_joints = base_state[1:][robot._ref_joint_pos_indexes]
        assert np.linalg.norm(perturbed - base_joints) > 0.09  # LIBERO-Plus perturbs by >= 0.1 rad
        if rollout == "perturbed_robot":
            # the robot starts at the perturbed pose, not the base task's stored one
            assert np.abs(joints - perturbed).max() < 0.02
            assert np.linalg.norm(joints - base_joints) > 0.08
        else:
            # the authors' reset() + set_init_state(base state): every joint rewritten, perturbation gone
            assert np.abs(joints - base_joints).max() < 0.02
            assert np.linalg.norm(joints - perturbed) > 0.08
        # the pitfall: the base init state alone puts the robot back to the unperturbed pose
        inner.set_init_state(base_state)
        np.testing.assert_allclose(inner.sim.data.qpos[robot._ref_joint_pos_indexes], base_joints)
    finally:
        env.close()


def test_layout_task_starts_from_its_stored_state():
    from nowwam.envs.liberoplus import task_init_state

    tasks, _ = runnable_tasks([t for t in liberoplus_protocol(["libero_spatial"], ["layout"])][:40])
    task = tasks[0]
    env = make_liberoplus_env(task.suite, task, **{**SMALL, "settle_steps": 0})
    try:
        env.reset()
        stored, _ = task_init_state(task)
        state = env.base_env.sim_env.inner.sim.get_state().flatten()
        np.testing.assert_allclose(state[1:], stored[0][1:])  # every qpos / qvel as stored (not a sampled placement)
    finally:
        env.close()


def test_sensor_noise_hits_agent_view_only():
    task = _first("noise", noise_type="gaussian_blur", severity=5)
    env = make_liberoplus_env(task.suite, task, **{**SMALL, "settle_steps": 0})
    try:
        env.reset()
        sim_env = env.base_env.sim_env
        noisy = {k: v.copy() for k, v in sim_env.last_obs.items() if k.endswith("_image")}
        sim_env.inner.noise = 0  # same state, noise off
        clean = sim_env._observe()
        assert np.array_equal(noisy["robot0_eye_in_hand_image"], clean["robot0_eye_in_hand_image"])
        diff = np.abs(noisy["agentview_image"].astype(int) - clean["agentview_image"].astype(int))
        assert diff.mean() > 1.0
        # blur: less high-frequency energy than the clean frame
        assert np.abs(np.diff(noisy["agentview_image"].astype(int), axis=0)).mean() < np.abs(
            np.diff(clean["agentview_image"].astype(int), axis=0)).mean()
    finally:
        env.close()


def test_fog_needs_256_render_then_resizes():
    task = _first("noise", noise_type="fog", severity=3)
    with pytest.raises(ValueError, match="render_size=256"):
        make_liberoplus_env(task.suite, task, **SMALL)
    env = make_liberoplus_env(task.suite, task, image_size=32, render_size=256, wrist=False, settle_steps=1, max_steps=2)
    try:
        td = env.reset()
        assert td["observation", "image"].shape == (3, 32, 32) and td["observation", "image"].dtype == torch.uint8
        assert env.base_env.sim_env.last_obs["agentview_image"].shape == (256, 256, 3)
    finally:
        env.close()


def test_missing_assets_are_named_with_the_setting():
    light = _first("light")
    missing = missing_assets(light)
    assert missing and all("scenes" in m or "textures" in m or "<" in m for m in missing)
    with pytest.raises(MissingAssetsError) as info:
        make_liberoplus_env(light.suite, light, **SMALL)
    assert missing[0] in str(info.value) and "NOWWAM_LIBEROPLUS_ASSETS" in str(info.value)
    ok, bad = runnable_tasks(liberoplus_protocol(["libero_spatial"], ["light", "camera"])[:: 40])
    assert ok and bad and all(t.category == "camera" for t in ok) and all("light" in name for name in bad)


def test_scene_style_textures_are_checked():
    # issue 12 item 13: a libero_object background task passed the check and then failed with
    # MissingAssetsError textures/CarbonFiber001_COL_6K.png (its floor style is set in code, not in the scene XML)
    task = next(t for t in liberoplus_protocol(["libero_object"], ["background"])
                if t.name == "pick_up_the_alphabet_soup_and_place_it_in_the_basket_table_1")
    missing = missing_assets(task)
    assert any(m.endswith("textures/CarbonFiber001_COL_6K.png") for m in missing), missing
    ok, bad = runnable_tasks([task])
    assert not ok and task.name in bad


def test_docs_runnable_count_comes_from_the_check():
    import re
    from collections import Counter
    from pathlib import Path

    ok, _ = runnable_tasks(liberoplus_protocol())
    counts = Counter(t.category for t in ok)
    docs = (Path(__file__).resolve().parents[2] / "docs" / "envs.md").read_text()
    stated = re.search(r"With the standard tree ([\d,]+) tasks are runnable", docs)
    assert stated and int(stated.group(1).replace(",", "")) == len(ok), (len(ok), dict(counts))
    assert f"{counts['background']} Background tasks" in docs, dict(counts)
    totals = Counter(t.category for t in liberoplus_protocol())
    for category, label in (("light", "Light"), ("background", "Background"), ("layout", "Layout")):
        assert f"{label} {counts[category]:,} of {totals[category]:,}" in docs, dict(counts)  # the table section


@pytest.mark.parametrize("category", ["light", "background", "layout"])
def test_tasks_with_missing_files_run_on_flagged_stand_ins(category, tmp_path):
    tasks = liberoplus_protocol(["libero_goal"], [category])[:60]
    _, missing = runnable_tasks(tasks)
    task = next(t for t in tasks if t.name in missing)
    env = make_liberoplus_env(task.suite, task, stand_in_assets=True, stand_in_cache=tmp_path,
                              **{**SMALL, "render_size": 32})
    try:
        td = env.reset()
        assert td["observation", "image"].float().mean() > 5  # a rendered scene
        fields = env.base_env.episode_record_fields()
        assert fields["stand_in_assets"] is True and fields["stand_in_files"]
        env.rand_step(td)
    finally:
        env.close()
