"""Shared fixtures for simulator tests: headless GL before anything imports MuJoCo."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
