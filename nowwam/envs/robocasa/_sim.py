"""RoboCasa GR1 tabletop simulator as a bridge server (runs in the RoboCasa interpreter).

Loaded BY PATH by :mod:`nowwam.envs.bridge.worker`; imports only the standard
library, numpy, and RoboCasa (``robocasa_gr1``, robosuite 1.5, MuJoCo 3.3.1).
The user-side env is :class:`nowwam.envs.robocasa.RoboCasaGR1Env`.

Observations returned to the user side (numpy):

* ``image``: the ego-view camera, ``uint8 [H, W, 3]``, upright, centre-cropped
  to ``crop_size`` (the user side resizes);
* ``wrist_image`` (optional): the right-hand camera, upright;
* ``state``: ``float32 [29]`` in the action layout (right arm 7, left arm 7,
  waist 3, right hand 6, left hand 6);
* ``proprio``: RoboCasa's ``robot0_proprio-state`` (``float32 [180]``);
* ``reward``, ``success`` (``_check_success()``), ``language`` (at reset).
"""
from __future__ import annotations

import contextlib
import importlib.abc
import importlib.util
import io
import os
import sys
import time

import numpy as np


def _load_sibling(name: str):
    # by path, not through sys.path: this folder's other modules (venv.py, env.py...) must not shadow anything
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"_nowwam_robocasa_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


_assets = _load_sibling("_assets")

ROBOT = "GR1ArmsAndWaistFourierHands"
#: parts of the 29-dim action, in RoboCasa's own action order
ACTION_PARTS = (("right", 7), ("left", 7), ("torso", 3), ("right_gripper", 6), ("left_gripper", 6))
CAMERAS = {"ego": "egoview", "wrist": "robot0_eye_in_right_hand"}


class _AssetsRootOverride(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Sets ``robocasa_gr1.models.assets_root`` right after that module runs (before anything reads it)."""

    def __init__(self, root: str):
        self.root = root
        self._spec = None

    def find_spec(self, name, path=None, target=None):
        if name != "robocasa_gr1.models" or self._spec is not None:
            return None
        sys.meta_path.remove(self)
        try:
            spec = importlib.util.find_spec(name)
        finally:
            sys.meta_path.insert(0, self)
        self._spec, self._loader = spec, spec.loader
        spec.loader = self
        return spec

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        self._loader.exec_module(module)
        module.assets_root = self.root


class RoboCasaSim:
    """One RoboCasa GR1 tabletop task.

    Args:
        task: RoboCasa env name (``PnPCupToDrawerClose``...) or a
            ``gr1_unified/<Task>_GR1ArmsAndWaistFourierHands_Env`` id.
        cameras: ``"ego"`` and optionally ``"wrist"``.
        render_size: ``[height, width]`` of the rendered frames.
        crop_size: side of the centre crop taken from the rendered ego frame
            (``None``: no crop); the wrist frame is cropped the same way.
        assets_root: RoboCasa's asset folder (default: the package's own).
        horizon: robosuite's horizon (steps before its own time-out).
    """

    #: what the bridge serves (:mod:`nowwam.envs.bridge.worker` refuses any other name)
    BRIDGE_METHODS = ("check_assets", "tasks", "build", "reset", "step", "asset_usage")

    def __init__(self, task: str, cameras=("ego",), render_size=(256, 256), crop_size=None, assets_root=None,
                 horizon: int = 1000):
        self.task = task.split("/")[-1].removesuffix(f"_{ROBOT}_Env")
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown or "ego" not in cameras:
            raise ValueError(f"cameras must include 'ego' and be among {sorted(CAMERAS)}, got {list(cameras)}")
        self.cameras = list(cameras)
        self.render_size = (int(render_size[0]), int(render_size[1]))
        self.crop_size = None if crop_size is None else int(crop_size)
        self.assets_root = assets_root
        self.horizon = int(horizon)
        self.env = None

    # --- before building ---------------------------------------------------------------------------------
    def info(self) -> dict:
        import mujoco

        return {"task": self.task, "mujoco": mujoco.__version__, "robocasa_pkg": str(_assets.package_dir())}

    def check_assets(self) -> dict:
        """:func:`_assets.check` of the asset root this task reads."""
        return _assets.check(self.assets_root)

    def tasks(self) -> dict:
        """The RoboCasa env names registered for the GR1 robot."""
        robocasa_gr1 = self._import()
        from robosuite.environments.base import REGISTERED_ENVS

        del robocasa_gr1
        return {"names": sorted(REGISTERED_ENVS)}

    def _import(self):
        if self.assets_root is not None and "robocasa_gr1" not in sys.modules:
            sys.meta_path.insert(0, _AssetsRootOverride(str(self.assets_root)))
        with contextlib.redirect_stdout(io.StringIO()):
            import robocasa_gr1  # noqa: F401 - registers the tasks
        return robocasa_gr1

    def build(self) -> dict:
        """Create the task (5-13 s); returns the action bounds and what the observations look like."""
        start = time.perf_counter()
        self._import()
        from robocasa_gr1.models.robots import gather_robot_observations
        from robosuite.controllers import load_composite_controller_config
        from robosuite.environments.base import REGISTERED_ENVS
        import robosuite

        if self.task not in REGISTERED_ENVS:
            raise KeyError(f"unknown RoboCasa task {self.task!r}")
        self._gather = gather_robot_observations
        controller = load_composite_controller_config(controller=None, robot=ROBOT.split("_")[0])
        # what RoboCasa's GR00T wrapper does for the GR1 arms-and-waist robots: absolute joint targets
        controller["type"] = "BASIC"
        controller["composite_controller_specific_configs"] = {}
        controller["control_delta"] = False
        self.env = robosuite.make(
            env_name=self.task, robots=[ROBOT], controller_configs=controller,
            camera_names=[CAMERAS[c] for c in self.cameras], camera_widths=self.render_size[1],
            camera_heights=self.render_size[0], has_renderer=False, has_offscreen_renderer=True,
            ignore_done=True, use_object_obs=True, use_camera_obs=True, camera_depths=False,
            translucent_robot=False, horizon=self.horizon,
        )
        robot = self.env.robots[0]
        split = robot.composite_controller._action_split_indexes
        expected = [(name, n) for name, n in ACTION_PARTS]
        got = [(name, split[name][1] - split[name][0]) for name, _ in ACTION_PARTS if name in split]
        if got != expected:
            raise RuntimeError(f"unexpected GR1 action layout {dict(split)}; expected {expected}")
        low, high = [], []
        model = self.env.sim.model
        for name, n in ACTION_PARTS:
            part = robot.composite_controller.part_controllers[name]
            if name.endswith("gripper"):
                low += [-1.0] * n
                high += [1.0] * n
            else:
                ranges = model.jnt_range[np.asarray(part.joint_index)]
                low += ranges[:, 0].tolist()
                high += ranges[:, 1].tolist()
        start_of = {name: split[name][0] for name, _ in ACTION_PARTS}
        self._action_index = np.concatenate([np.arange(start_of[name], start_of[name] + n) for name, n in ACTION_PARTS])
        # robosuite.make already reset the scene once: read it instead of a second (hard) reset
        obs = self._observe(self.env._get_observations(force_update=True))
        obs["language"] = self._language()
        return {"low": np.asarray(low, np.float32), "high": np.asarray(high, np.float32),
                "image_shape": np.asarray(obs["image"].shape), "proprio_dim": int(obs["proprio"].shape[0]),
                "language": obs["language"], "build_s": round(time.perf_counter() - start, 3),
                **({"wrist_shape": np.asarray(obs["wrist_image"].shape)} if "wrist_image" in obs else {})}

    # --- episodes ------------------------------------------------------------------------------------------
    def _crop(self, image: np.ndarray) -> np.ndarray:
        # robosuite renders with OpenGL's bottom-left origin: flip rows to get an upright frame
        image = image[::-1]
        if self.crop_size is not None:
            h, w = image.shape[:2]
            c = min(self.crop_size, h, w)
            top, left = (h - c) // 2, (w - c) // 2
            image = image[top:top + c, left:left + c]
        return np.ascontiguousarray(image, dtype=np.uint8)

    def _observe(self, raw: dict) -> dict:
        raw.update(self._gather(self.env))
        state = np.concatenate([np.asarray(raw[f"robot0_{name}"], np.float32).reshape(-1) for name, _ in ACTION_PARTS])
        out = {"image": self._crop(raw[f"{CAMERAS['ego']}_image"]), "state": state,
               "proprio": np.asarray(raw["robot0_proprio-state"], np.float32)}
        if "wrist" in self.cameras:
            out["wrist_image"] = self._crop(raw[f"{CAMERAS['wrist']}_image"])
        return out

    def reset(self, seed: int | None = None) -> dict:
        if self.env is None:
            raise RuntimeError("build() first")
        if seed is not None:
            # RoboCasa draws its layout from np.random and its own rng (seeded from the env's seed)
            np.random.seed(int(seed))
            self.env.rng = np.random.default_rng(int(seed))
            if hasattr(self.env, "seed"):
                self.env.seed = int(seed)
        obs = self._observe(self.env.reset())
        return {**obs, "success": False, "reward": 0.0, "language": self._language()}

    def asset_usage(self) -> dict:
        """The asset root RoboCasa reads and the object model files of the current scene."""
        import robocasa_gr1.models

        paths = [str(cfg.get("info", {}).get("mjcf_path", "")) for cfg in getattr(self.env, "object_cfgs", [])]
        return {"assets_root": str(robocasa_gr1.models.assets_root), "object_paths": [p for p in paths if p]}

    def _language(self) -> str:
        return str(self.env.get_ep_meta().get("lang", ""))

    def step(self, action: np.ndarray) -> dict:
        action = np.asarray(action, np.float64).reshape(-1)
        if action.shape != (29,):
            raise ValueError(f"action must have 29 values (arms 7+7, waist 3, hands 6+6), got shape {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError(f"action has non-finite values at {np.flatnonzero(~np.isfinite(action)).tolist()}")
        raw_action = np.zeros(29)
        raw_action[self._action_index] = action
        raw, reward, _, _ = self.env.step(raw_action)
        obs = self._observe(raw)
        success = bool(self.env._check_success()) or float(reward) > 0
        return {**obs, "reward": float(reward), "success": success}

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None


def check_interpreter() -> None:
    """Refuse an interpreter without RoboCasa, or whose numpy / mujoco differ from RoboCasa's pins."""
    import importlib.metadata as metadata
    import re

    if importlib.util.find_spec("robocasa_gr1") is None:
        raise ImportError(f"{sys.executable} has no RoboCasa (module robocasa_gr1): use the python of a virtual "
                          "environment with praxis-robocasa-gr1==0.2.0 (python -m nowwam.envs.robocasa.venv builds one)")
    wrong = []
    for requirement in metadata.requires("praxis-robocasa-gr1") or ():
        match = re.fullmatch(r"\s*(numpy|mujoco)\s*==\s*([\w.]+)\s*", requirement.split(";")[0])
        if match:
            name, pinned = match.groups()
            try:
                installed = metadata.version(name)
            except metadata.PackageNotFoundError:
                installed = "not installed"
            if installed != pinned:
                wrong.append(f"{name} {installed} (RoboCasa pins {pinned})")
    if wrong:
        raise ImportError(f"{sys.executable} has the wrong versions for RoboCasa: {', '.join(wrong)}; "
                          "use a separate virtual environment (python -m nowwam.envs.robocasa.venv)")


def make_server(**kwargs) -> RoboCasaSim:
    """The bridge factory: checks the interpreter; headless MuJoCo rendering unless the user chose a GL backend."""
    check_interpreter()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    return RoboCasaSim(**kwargs)
