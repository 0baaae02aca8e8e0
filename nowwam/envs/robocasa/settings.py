"""Where the RoboCasa interpreter and assets are: settings and their defaults.

* ``NOWWAM_ROBOCASA_PYTHON`` (or ``python=``): the Python of the separate
  RoboCasa virtual environment. Default: ``<venv>/bin/python`` of the cached
  venv that :mod:`nowwam.envs.robocasa.venv` builds.
* ``NOWWAM_ROBOCASA_VENV``: where that venv is built
  (default ``~/.cache/nowwam/robocasa-venv``).
* ``NOWWAM_ROBOCASA_ASSETS`` (or ``assets=``): RoboCasa's asset folder (the
  layout its ``download_kitchen_assets.py`` writes: ``textures/``,
  ``fixtures/``, ``objects/objaverse``...). Default: the installed package's
  ``robocasa_gr1/models/assets``, where the downloader writes.
"""
from __future__ import annotations

import os
from pathlib import Path

__all__ = ["ASSETS_ENV_VAR", "PYTHON_ENV_VAR", "VENV_ENV_VAR", "default_venv", "robocasa_assets", "robocasa_python"]

PYTHON_ENV_VAR = "NOWWAM_ROBOCASA_PYTHON"
VENV_ENV_VAR = "NOWWAM_ROBOCASA_VENV"
ASSETS_ENV_VAR = "NOWWAM_ROBOCASA_ASSETS"


def default_venv() -> Path:
    """The RoboCasa venv folder (``$NOWWAM_ROBOCASA_VENV`` or ``~/.cache/nowwam/robocasa-venv``).

    Examples:
        >>> default_venv().name  # doctest: +SKIP
        'robocasa-venv'
    """
    env = os.environ.get(VENV_ENV_VAR)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "nowwam" / "robocasa-venv"


def robocasa_python(python: str | os.PathLike | None = None) -> str:
    """The RoboCasa interpreter: ``python``, else ``$NOWWAM_ROBOCASA_PYTHON``, else the cached venv's.

    Nothing is checked here beyond the default's existence; the bridge says
    what is wrong with an interpreter it cannot use.

    Raises:
        FileNotFoundError: nothing given and no cached venv, with the command that builds one.
    """
    if python is not None:
        return str(python)
    if os.environ.get(PYTHON_ENV_VAR):
        return os.environ[PYTHON_ENV_VAR]
    candidate = default_venv() / "bin" / "python"
    if candidate.exists():
        return str(candidate)
    raise FileNotFoundError(
        f"no RoboCasa interpreter: set ${PYTHON_ENV_VAR} (or python=) to the python of a virtual environment with "
        f"praxis-robocasa-gr1==0.2.0, or build one at {candidate.parent.parent} with "
        "`python -m nowwam.envs.robocasa.venv` (or scripts/build_robocasa_env.sh)"
    )


def robocasa_assets(assets: str | os.PathLike | None = None) -> str | None:
    """The asset folder setting: ``assets``, else ``$NOWWAM_ROBOCASA_ASSETS``, else ``None`` (the package's)."""
    if assets is not None:
        return str(Path(assets).expanduser())
    env = os.environ.get(ASSETS_ENV_VAR)
    return str(Path(env).expanduser()) if env else None
