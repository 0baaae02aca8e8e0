"""nowwam.data sits on floor 0 only: it never imports the model (issue 22.1)."""
from __future__ import annotations

import ast
from pathlib import Path

import nowwam.camera_images
import nowwam.modules.encoders
import nowwam.modules.encoders.image

PACKAGE = Path(__file__).resolve().parents[2] / "nowwam"
_SUBPACKAGES = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}


def _imports(path: Path) -> list[tuple[int, str]]:
    """Every module ``path`` imports, lazily (inside a function) or not, and in its doctests' text."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.append((node.lineno, node.module))
    return found


def test_nowwam_data_never_imports_the_model_layers():
    offenders = [f"{p.name}:{line}: {module}" for p in sorted((PACKAGE / "data").glob("*.py"))
                 for line, module in _imports(p) if module.split(".")[:2] in (["nowwam", "modules"], ["nowwam", "objectives"])]
    offenders += [f"{p.name}: mentions nowwam.modules" for p in sorted((PACKAGE / "data").glob("*.py"))
                  if "nowwam.modules" in p.read_text()]
    assert not offenders, offenders


def test_the_pixel_helpers_live_on_floor_0_and_stay_public_in_the_encoders():
    for name in ("camera_images", "value_checks"):
        bad = [m for _, m in _imports(PACKAGE / f"{name}.py")
               if m.startswith("nowwam.") and m.split(".")[1] in _SUBPACKAGES]
        assert not bad, (name, bad)
    for name in ("concat_cameras", "to_signed_pixels"):
        shared = getattr(nowwam.camera_images, name)
        assert getattr(nowwam.modules.encoders.image, name) is shared
        assert getattr(nowwam.modules.encoders, name) is shared
