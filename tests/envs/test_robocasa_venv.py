"""The RoboCasa venv builder: cached once built, and a failed step is named."""
import json
from pathlib import Path

import pytest

from nowwam.envs.robocasa.venv import REQUIREMENT, STAMP, build_robocasa_venv


def test_a_failed_step_is_named(tmp_path):
    with pytest.raises(RuntimeError, match="failed at 'venv'"):
        build_robocasa_venv(tmp_path / "v", base_python="/nonexistent/python3")


@pytest.mark.slow
def test_built_venv_is_reused(robocasa_python):
    folder = Path(robocasa_python).parent.parent
    if not (folder / STAMP).exists():
        pytest.skip(f"{robocasa_python} was not built by nowwam.envs.robocasa.venv ($NOWWAM_ROBOCASA_PYTHON points elsewhere)")
    stamp = json.loads((folder / STAMP).read_text())
    assert stamp["requirement"] == REQUIREMENT and stamp["stand_in_assets"]
    assert build_robocasa_venv(folder) == Path(robocasa_python)  # no rebuild: the stamp says it is complete
    assert json.loads((folder / STAMP).read_text()) == stamp
