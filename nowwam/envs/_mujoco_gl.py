"""Headless MuJoCo rendering backend selection.

MuJoCo picks its OpenGL backend from ``MUJOCO_GL`` the first time it is
imported, and robosuite picks its context class from the same variable, so the
variable must be set before ``libero`` / ``robosuite`` are imported. On a
headless machine the GLFW default fails; EGL (Mesa's software EGL works without
a GPU) is the fastest option here, OSMesa the most portable fallback.
"""
from __future__ import annotations

import os

__all__ = ["ensure_headless_gl"]

_VALID = ("egl", "osmesa", "glfw", "cgl", "wgl")


def ensure_headless_gl(default: str = "egl") -> str:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) if the user has not.

    Args:
        default: backend used when ``MUJOCO_GL`` is unset.

    Returns:
        The backend in effect.

    Raises:
        ValueError: if ``MUJOCO_GL`` holds an unknown backend.

    Examples:
        >>> ensure_headless_gl() in ("egl", "osmesa", "glfw", "cgl", "wgl")
        True
    """
    backend = os.environ.setdefault("MUJOCO_GL", default).lower()
    if backend not in _VALID:
        raise ValueError(
            f"MUJOCO_GL={backend!r} is not a MuJoCo backend; use one of {_VALID} "
            "(headless Linux: 'egl' or 'osmesa')."
        )
    if backend in ("egl", "osmesa"):
        # PyOpenGL must agree with MuJoCo, otherwise context creation fails
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend
