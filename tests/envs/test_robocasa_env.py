"""RoboCasa GR1 tabletop through the bridge: specs, episodes, seeds and the errors a user meets.

The simulator runs for real in the RoboCasa venv (built by the ``robocasa_python``
fixture when absent), with whatever assets it has; on CI those are stand-ins.
"""
from __future__ import annotations

import sys

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from nowwam.envs.bridge import InterpreterError
from nowwam.envs.robocasa import (
    MAX_STEPS,
    ROBOCASA_TASKS,
    MissingRoboCasaAssetsError,
    gym_id,
    make_robocasa_env,
    resolve_task,
)


def test_protocol_task_list_and_ids():
    assert len(ROBOCASA_TASKS) == 24 and len(set(ROBOCASA_TASKS)) == 24 and MAX_STEPS == 720
    assert sum(t.startswith("PosttrainPnPNovelFrom") for t in ROBOCASA_TASKS) == 18
    for task in ROBOCASA_TASKS:
        assert resolve_task(gym_id(task)) == task
    with pytest.raises(ValueError, match="did you mean 'PnPMilkToMicrowaveClose'"):
        resolve_task("PnPMilkToMicrowave")
    with pytest.raises(ValueError, match="must look like"):
        resolve_task("gr1_unified/PnPCupToDrawerClose")


def test_interpreter_without_robocasa_is_named():
    # this interpreter (the user's) has no robocasa_gr1: a clear error, not an import traceback later
    with pytest.raises(InterpreterError, match="has no RoboCasa"):
        make_robocasa_env("PnPCupToDrawerClose", python=sys.executable, build_timeout=60)
    with pytest.raises(InterpreterError, match="cannot start the worker interpreter"):
        make_robocasa_env("PnPCupToDrawerClose", python="/nonexistent/robocasa/bin/python")


def test_bad_arguments_fail_before_a_worker_starts():
    with pytest.raises(ValueError, match="crop_size"):
        make_robocasa_env("PnPCupToDrawerClose", render_size=64, crop_size=128, python="/nonexistent")
    with pytest.raises(ValueError, match="max_steps"):
        make_robocasa_env("PnPCupToDrawerClose", max_steps="longest", python="/nonexistent")


@pytest.mark.slow
def test_missing_assets_name_what_and_how(robocasa_python, tmp_path):
    with pytest.raises(MissingRoboCasaAssetsError) as info:
        make_robocasa_env("PnPCupToDrawerClose", python=robocasa_python, assets=tmp_path / "no_assets")
    text = str(info.value)
    for expected in ("objects/objaverse", "objects/aigen_objs", "textures", "download_kitchen_assets",
                     "nowwam.envs.robocasa.assets generate"):
        assert expected in text, expected


@pytest.mark.slow
def test_specs_episode_and_seeds(robocasa_python):
    env = make_robocasa_env("PnPCupToDrawerClose", python=robocasa_python, image_size=32, render_size=64,
                            crop_size=48, wrist=True, max_steps=3, seed=0)
    try:
        base = env.base_env
        assert base.stand_in_assets in (True, False) and base.max_episode_steps == 3
        check_env_specs(env)
        low, high = env.action_spec.space.low, env.action_spec.space.high
        assert env.action_spec.shape == (29,) and torch.isfinite(low).all() and (low < high).all()
        env.set_seed(7)
        first = env.reset()
        assert first["observation", "image"].shape == (3, 32, 32) and first["observation", "image"].dtype == torch.uint8
        assert first["observation", "wrist_image"].shape == (3, 32, 32)
        assert first["observation", "state"].shape == (29,) and first["observation", "proprio"].shape == (180,)
        assert "drawer" in first["language_instruction"]
        # holding the pose: the joints stay put, the episode is truncated at max_steps
        td = first.clone()
        for step in range(3):
            td["action"] = td["observation", "state"].clone()
            td = env.step(td)["next"]
        assert bool(td["truncated"]) and bool(td["done"]) and not bool(td["terminated"])
        assert (td["observation", "state"][:17] - first["observation", "state"][:17]).abs().max() < 0.05
        # seed k is episode k: the same seed gives the same scene
        env.set_seed(7)
        again = env.reset()
        assert torch.equal(again["observation", "state"], first["observation", "state"])
        assert again["language_instruction"] == first["language_instruction"]
        with pytest.raises(ValueError, match="shape"):
            env.base_env._step(env.base_env.full_action_spec.zero().set("action", torch.zeros(7)))
    finally:
        env.close()
    assert not base._bridge.alive


@pytest.mark.slow
def test_asset_folder_setting_is_what_robocasa_reads(robocasa_python, tmp_path):
    # a copy of the (complete) asset folder elsewhere: RoboCasa must read that copy, not the package's
    import shutil

    from nowwam.envs.robocasa import check_assets

    root = tmp_path / "my_assets"
    shutil.copytree(check_assets(robocasa_python)["root"], root)
    env = make_robocasa_env("PnPCanToDrawerClose", python=robocasa_python, assets=root, image_size=None,
                            render_size=32, crop_size=None, max_steps=2)
    try:
        used = env.base_env._bridge.call("asset_usage")
        assert used["assets_root"] == str(root) and env.base_env.assets_root == str(root.resolve())
        assert used["object_paths"] and all(p.startswith(str(root)) for p in used["object_paths"]), used
    finally:
        env.close()
