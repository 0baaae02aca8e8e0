"""Clearly flagged stand-ins for the LIBERO-Plus asset files the PyPI packages do not ship.

With the standard LIBERO asset tree 2,985 of the 10,030 LIBERO-Plus tasks lack
files from LIBERO-Plus's asset archive: every Light task (one of ~1,000
``scenes/lights/*_light_sync_modified_<i>.xml`` scenes), most Background tasks
(``scenes/tabletop_table_<texture>.xml`` scenes, floor / wall style textures)
and the added-distractor Layout tasks (13 ``new_objects/.../MJCF/*.xml``
objects). :func:`stand_in_asset_root` builds, in a cache folder (never in
site-packages), an asset tree that links every real file and generates only
the missing ones, as :mod:`nowwam.envs.robocasa._assets` does for RoboCasa:

* a missing scene: the nearest parent problem class's scene (the task's base
  scene), with its lights changed (Light: intensity, direction and position
  drawn from the light id) or its table texture swapped for a flat stand-in
  texture (Background);
* a missing texture: a flat-colour PNG;
* a missing object: a primitive box with the robosuite object sites and a free
  joint (so the task's stored init state still fits).

Every generated file carries the :data:`STAND_IN_MARK` (an XML comment; the
tree's ``NOWWAM_STAND_INS.json`` lists them) and the episodes that use one are
recorded with ``stand_in_assets: true`` and reported as NOT comparable with
published results. The real files win: a file present in the real tree is
always linked, and a stand-in whose real file has appeared since is removed.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from nowwam.envs.liberoplus.assets import _assets_root, _bddl_info, _scene_by_problem, missing_assets
from nowwam.envs.liberoplus.tasks import LiberoPlusTask, _package_root
from nowwam.folder_lock import exclusive
from nowwam.safe_write import atomic_write

__all__ = ["CACHE_ENV_VAR", "STAND_IN_MARK", "MANIFEST", "stand_in_asset_root", "stand_in_files"]

#: Written into every generated file.
STAND_IN_MARK = "nowwam STAND-IN LIBERO-Plus asset: not the real file, episodes using it are NOT comparable"
#: The list of generated files, at the top of the stand-in tree.
MANIFEST = "NOWWAM_STAND_INS.json"


#: Environment variable naming the folder the stand-in trees are built in.
CACHE_ENV_VAR = "NOWWAM_LIBEROPLUS_STAND_INS"


def _default_cache() -> Path:
    return Path(os.environ.get(CACHE_ENV_VAR) or Path.home() / ".cache" / "nowwam" / "liberoplus_stand_ins")


@functools.lru_cache(maxsize=None)
def _problem_parents() -> dict[str, str]:
    # problem class (lower case) -> its parent class (lower case), from the problem modules' source
    parents = {}
    for path in sorted((_package_root() / "envs" / "problems").glob("*.py")):
        for match in re.finditer(r"^class (\w+)\(([\w.]+)\):", path.read_text(), re.M):
            parents[match.group(1).lower()] = match.group(2).lower()
    return parents


def _base_scene(problem: str, root: Path) -> Path:
    """The scene of the nearest ancestor class of ``problem`` whose scene file exists in the real tree."""
    scenes, parents = _scene_by_problem(), _problem_parents()
    seen, name = set(), parents.get(problem.lower())
    while name is not None and name not in seen:
        seen.add(name)
        scene = scenes.get(name, {}).get("scene_xml")
        if scene is not None and (root / scene).is_file():
            return root / scene
        name = parents.get(name)
    raise FileNotFoundError(f"no parent of LIBERO-Plus problem class {problem!r} has a scene under {root}")


def _rng(text: str) -> np.random.Generator:
    return np.random.default_rng(int(hashlib.sha1(text.encode()).hexdigest()[:12], 16))


def _absolute_files(tree: ET.ElementTree, folder: Path) -> None:
    # the stand-in lives elsewhere: its references must keep pointing at the base scene's files
    for element in tree.iter():
        ref = element.get("file")
        if ref and not os.path.isabs(ref):
            element.set("file", str((folder / ref).resolve()))


def _write_xml(path: Path, tree: ET.ElementTree, what: str) -> None:
    body = ET.tostring(tree.getroot(), encoding="unicode")
    atomic_write(path, f"<!-- {STAND_IN_MARK}; {what} -->\n{body}\n")


def _light_scene(path: Path, base: Path, rel: str) -> str:
    tree = ET.parse(base)
    _absolute_files(tree, base.parent)
    rng = _rng(rel)
    lights = list(tree.iter("light"))
    for light in lights:
        scale = rng.uniform(0.35, 1.6)  # dimmer or brighter, as the archive's light variants are
        diffuse = np.array([float(x) for x in (light.get("diffuse") or "0.7 0.7 0.7").split()])
        light.set("diffuse", " ".join(f"{v:.3f}" for v in np.clip(diffuse * scale * rng.uniform(0.8, 1.2, 3), 0, 1)))
        direction = np.array([float(x) for x in (light.get("dir") or "0 0 -1").split()]) + rng.normal(0, 0.35, 3)
        light.set("dir", " ".join(f"{v:.3f}" for v in direction / max(np.linalg.norm(direction), 1e-6)))
        if light.get("pos"):
            pos = np.array([float(x) for x in light.get("pos").split()]) + rng.normal(0, 0.5, 3)
            light.set("pos", " ".join(f"{v:.3f}" for v in pos))
    _write_xml(path, tree, f"{base.name} with its {len(lights)} light(s) changed")
    return "light scene"


def _texture(path: Path, rel: str) -> str:
    from PIL import Image

    import io

    colour = tuple(int(c) for c in _rng(rel).integers(40, 216, 3))
    buffer = io.BytesIO()
    Image.new("RGB", (64, 64), colour).save(buffer, format="PNG" if path.suffix.lower() == ".png" else "JPEG")
    atomic_write(path, buffer.getvalue())  # never through a link planted in the cache
    return "texture"


def _background_scene(path: Path, base: Path, rel: str, overlay: Path, root: Path) -> str:
    tree = ET.parse(base)
    _absolute_files(tree, base.parent)
    _materialise(overlay, root, Path("textures/nowwam_stand_in"))
    texture = overlay / "textures" / "nowwam_stand_in" / (Path(rel).stem + ".png")
    _texture(texture, rel)
    swapped = 0
    for element in tree.iter("texture"):
        if "table" in (element.get("name") or "") and element.get("file"):
            element.set("file", str(texture))
            swapped += 1
    _write_xml(path, tree, f"{base.name} with its table texture swapped for a flat one ({swapped} texture(s))")
    return "background scene"


def _primitive_object(path: Path, rel: str) -> str:
    name = Path(rel).stem
    colour = " ".join(f"{c / 255:.3f}" for c in _rng(rel).integers(40, 216, 3))
    xml = f"""<mujoco model="{name}">
  <worldbody>
    <body>
      <body name="object">
        <geom type="box" size="0.025 0.025 0.04" pos="0 0 0.04" density="300" friction="0.95 0.3 0.1" group="0" rgba="{colour} 1"/>
        <geom type="box" size="0.025 0.025 0.04" pos="0 0 0.04" conaffinity="0" contype="0" group="1" rgba="{colour} 1"/>
      </body>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 0" name="bottom_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 0.08" name="top_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="0.025 0.025 0.04" name="horizontal_radius_site"/>
    </body>
  </worldbody>
</mujoco>"""
    atomic_write(path, f"<!-- {STAND_IN_MARK}; a primitive box for {rel} -->\n{xml}\n")
    return "primitive object"


def _sync_dir(here: Path, real: Path) -> None:
    """Link every entry of the real folder into ``here`` (and only to the real tree)."""
    if not real.is_dir():
        return
    for entry in real.iterdir():
        link = here / entry.name
        if link.is_symlink() and os.readlink(link) != str(entry):
            link.unlink()
        if not link.exists() and not link.is_symlink():
            link.symlink_to(entry, target_is_directory=entry.is_dir())


def _materialise(overlay: Path, root: Path, rel_dir: Path) -> None:
    """Make ``overlay/rel_dir`` (and its parents) real folders whose other entries link to the real tree's."""
    here, real = overlay, root
    for part in rel_dir.parts:
        here, real = here / part, real / part
        if here.is_symlink():
            here.unlink()
        here.mkdir(exist_ok=True)
        _sync_dir(here, real)  # entries the real tree gained since are linked: real files win


def _load_manifest(overlay: Path) -> dict[str, str]:
    path = overlay / MANIFEST
    return json.loads(path.read_text()) if path.is_file() else {}


def stand_in_asset_root(
    tasks: Iterable[LiberoPlusTask],
    assets: str | os.PathLike | None = None,
    cache: str | os.PathLike | None = None,
) -> Path:
    """An asset tree for ``tasks``: the real files linked, flagged stand-ins for the missing ones.

    Args:
        tasks: the tasks that must be buildable.
        assets: the real asset root (as :func:`~nowwam.envs.liberoplus.configure_liberoplus_assets`).
        cache: where the tree is built (default ``$NOWWAM_LIBEROPLUS_STAND_INS``, else
            ``~/.cache/nowwam/liberoplus_stand_ins``).

    Returns:
        The tree's root, to pass as ``assets=``; :func:`stand_in_files` says
        which of a task's files in it are stand-ins.
    """
    root = _assets_root(assets)
    cache = Path(cache) if cache is not None else _default_cache()
    overlay = (cache / hashlib.sha1(str(root).encode()).hexdigest()[:12] / "assets").absolute()
    if Path(os.path.realpath(overlay)).is_relative_to(_package_root().parent.parent):
        raise ValueError(f"refusing to write stand-in assets inside the installed package ({overlay})")
    overlay.parent.mkdir(parents=True, exist_ok=True)
    with exclusive(overlay, "LIBERO-Plus stand-in assets"):
        if overlay.is_symlink():
            overlay.unlink()
        overlay.mkdir(exist_ok=True)
        _sync_dir(overlay, root)  # every real entry linked, and only to the real tree
        made = _load_manifest(overlay)
        for rel in [r for r in made if (root / r).exists()]:  # the real file appeared: it wins
            (overlay / rel).unlink(missing_ok=True)
            del made[rel]
        for rel in made:
            _materialise(overlay, root, Path(rel).parent)  # relinks what the real tree has now
        for task in tasks:
            problem, _ = _bddl_info(task.bddl_file if task.bddl_file.exists() else task.base_bddl_file)
            for _ in range(3):  # a generated scene may reveal the style textures it swaps in
                missing = [_relative(m, overlay, root) for m in missing_assets(task, overlay) if not m.startswith("<")]
                missing = [m for m in missing if not os.path.isabs(m) and m not in made]
                if not missing:
                    break
                for rel in missing:
                    path = overlay / rel
                    _materialise(overlay, root, Path(rel).parent)
                    if rel.startswith("scenes/") and rel.endswith(".xml"):
                        base = _base_scene(problem, root)
                        made[rel] = (_light_scene(path, base, rel) if task.category == "light"
                                     else _background_scene(path, base, rel, overlay, root))
                    elif rel.endswith(".xml"):
                        made[rel] = _primitive_object(path, rel)
                    elif Path(rel).suffix.lower() in (".png", ".jpg", ".jpeg"):
                        made[rel] = _texture(path, rel)
                    else:
                        raise FileNotFoundError(f"{task.name}: no stand-in for the missing file {root / rel}")
        atomic_write(overlay / MANIFEST, json.dumps(made, indent=1, sort_keys=True) + "\n")
    return overlay


def stand_in_files(task: LiberoPlusTask, assets: str | os.PathLike | None = None) -> list[str]:
    """The files of ``task`` that a stand-in tree has to generate (relative to the real root); empty: all real.

    A task runs on stand-ins exactly when the real tree lacks one of its files.
    """
    root = _assets_root(assets)
    return sorted({_relative(m, root) for m in missing_assets(task, root)})


def _relative(path: str, *roots: Path) -> str:
    if path.startswith("<"):
        return path
    for root in roots:
        for base in (Path(root), Path(os.path.realpath(root))):
            if Path(path).is_relative_to(base):
                return str(Path(path).relative_to(base))
    return path
