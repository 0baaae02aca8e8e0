"""The stand-in asset generator: what it writes, that it never overwrites, and that it says so.

Runs the real generator (``_assets.py``) with the RoboCasa interpreter into a
temporary asset root holding a few "real" files.
"""
from __future__ import annotations

import json
import shutil
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from nowwam.envs.robocasa.assets import MissingRoboCasaAssetsError, check_assets, generate_stand_in_assets, main

pytestmark = pytest.mark.slow


def _package_assets(python: str) -> Path:
    return Path(check_assets(python)["root"])


def test_generate_writes_stand_ins_and_never_overwrites(robocasa_python, tmp_path):
    root = tmp_path / "assets"
    real_texture = root / "textures" / "flat" / "white.png"
    real_texture.parent.mkdir(parents=True)
    real_texture.write_bytes(b"a real texture")
    real_cup = root / "objects" / "objaverse" / "cup" / "cup_0" / "model.xml"
    real_cup.parent.mkdir(parents=True)
    real_cup.write_text("<mujoco/>")
    # one real fixture whose meshes are missing (the microwave MuJoCo 3.3.1 needs patched)
    microwave = root / "fixtures" / "microwaves" / "hamilton_beach"
    shutil.copytree(_package_assets(robocasa_python) / "fixtures" / "microwaves" / "hamilton_beach", microwave,
                    ignore=shutil.ignore_patterns("visuals", "*.nowwam-orig"))
    if (microwave / "model.xml.nowwam-orig").exists():
        (microwave / "model.xml.nowwam-orig").unlink()
    original_xml = (_package_assets(robocasa_python) / "fixtures" / "microwaves" / "hamilton_beach" / "model.xml.nowwam-orig")
    if original_xml.exists():  # the package copy was patched by an earlier generate: start from the original
        shutil.copy(original_xml, microwave / "model.xml")
    assert 'shellinertia="true"' in (microwave / "model.xml").read_text()
    before = check_assets(robocasa_python, root)
    assert not before["complete"] and "objaverse" not in before["missing_registries"]

    counts = generate_stand_in_assets(robocasa_python, root)
    assert counts["textures"] >= 66 and counts["objects"] > 1000 and counts["meshes"] > 0 and counts["patched"] == 1
    assert real_texture.read_bytes() == b"a real texture" and real_cup.read_text() == "<mujoco/>"
    assert not list(real_cup.parent.parent.glob("*standin*")), "a category with real models got stand-ins"
    marker = json.loads((root / "NOWWAM_STAND_IN_ASSETS.json").read_text())
    assert "not comparable" in marker["what"]
    written = set(marker["written"])
    assert "textures/flat/white.png" not in written and not any(w.startswith("objects/objaverse/cup/") for w in written)
    assert "fixtures/microwaves/hamilton_beach/visuals/model_0.obj" in written
    assert marker["patched"] == ["fixtures/microwaves/hamilton_beach/model.xml"]
    assert "shellinertia" not in (microwave / "model.xml").read_text()
    assert 'shellinertia="true"' in (microwave / "model.xml.nowwam-orig").read_text()
    # the tiered shelf's success regions: geoms spawn_0 / spawn_1 in group 1 under the object body
    shelf = next((root / "objects" / "lightwheel" / "tiered_shelf").rglob("model.xml"))
    spawns = {g.get("name"): g.get("group") for g in ET.parse(shelf).getroot().iterfind("./worldbody/body/body/geom")
              if g.get("name", "").startswith("spawn_")}
    assert spawns == {"spawn_0": "1", "spawn_1": "1"}
    # the stand-in box mesh of the microwave body spans its collision boxes (visible where it collides)
    vertices = [line for line in (microwave / "visuals" / "model_0.obj").read_text().splitlines() if line.startswith("v ")]
    assert len(vertices) >= 8 * 6

    after = check_assets(robocasa_python, root)
    assert after["complete"] and after["stand_in"]
    again = generate_stand_in_assets(robocasa_python, root)  # idempotent: nothing new, nothing overwritten
    assert again["textures"] == again["objects"] == again["meshes"] == 0 and again["skipped"] > 1000
    assert set(json.loads((root / "NOWWAM_STAND_IN_ASSETS.json").read_text())["written"]) == written


def test_command_line_check_reports_missing(robocasa_python, tmp_path, capsys):
    assert main(["check", "--python", robocasa_python, "--root", str(tmp_path / "empty")]) == 1
    err = capsys.readouterr().err
    assert "RoboCasa assets are missing" in err and "download_groot_assets" in err
    assert main(["check", "--python", "/nonexistent/python"]) == 2
    assert issubclass(MissingRoboCasaAssetsError, FileNotFoundError)
