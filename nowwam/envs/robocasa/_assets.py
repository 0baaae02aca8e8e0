"""RoboCasa asset check and STAND-IN asset generator (runs in the RoboCasa interpreter).

Standalone on purpose: it imports the standard library, numpy and (for the
object categories) ``robocasa_gr1`` only, so it runs with the Python of the
separate RoboCasa virtual environment, by path::

    <robocasa python> nowwam/envs/robocasa/_assets.py check    [--root DIR]
    <robocasa python> nowwam/envs/robocasa/_assets.py generate [--root DIR]

(``python -m nowwam.envs.robocasa.assets ...`` does the same from the user's
environment through the bridge interpreter.)

No PyPI package ships RoboCasa's assets (textures, fixture meshes, objaverse /
aigen / sketchfab / lightwheel / infinigen object models); RoboCasa's own
``download_kitchen_assets.py`` / ``download_groot_assets.py`` fetch them. For
offline use and CI, ``generate`` writes STAND-INS where those scripts would:

* every texture the package references, as a flat-colour PNG;
* every missing fixture mesh, as the boxes of its body's collision geoms (or a
  1 cm cube when the body has none), so fixtures are visible where they collide;
* four primitive object models per category and source folder (cylinders for
  objects, a flat base with a low rim for receptacles, a two-level shelf with
  ``spawn_0`` / ``spawn_1`` regions (geoms in group 1) for tiered shelves and
  baskets, which their success checks read).

MuJoCo 3.3.1 rejects ``shellinertia="true"`` on the hamilton_beach microwave's
mesh geoms; in fixture files whose meshes were generated here, the attribute is
dropped (the original is kept as ``model.xml.nowwam-orig``).

It never overwrites a file that exists, skips an object category folder that
already holds models it did not write, and records everything it wrote in
``NOWWAM_STAND_IN_ASSETS.json`` at the asset root. Results obtained with
stand-ins are NOT comparable with published RoboCasa scores (objects are
primitives; robot, controller, task logic, language and success checks are real).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import struct
import sys
import time
import xml.etree.ElementTree as ET
import zlib
from pathlib import Path

MARKER = "NOWWAM_STAND_IN_ASSETS.json"
MARKER_VERSION = 1
_TEXTURE_RE = re.compile(r"textures/[A-Za-z0-9_./-]+\.png")
_OBJECT_XML_RE = re.compile(r"objects/([A-Za-z0-9_]+)/([A-Za-z0-9_]+)/([A-Za-z0-9_]+)/model\.xml")
#: object registries and the folder each is downloaded to
REGISTRY_FOLDERS = {"objaverse": "objaverse", "aigen": "aigen_objs", "infinigen": "infinigen",
                    "sketchfab": "sketchfab", "lightwheel": "lightwheel"}
#: which download script fetches each registry (RoboCasa's own scripts)
REGISTRY_SCRIPTS = {"objaverse": "download_kitchen_assets.py", "aigen": "download_kitchen_assets.py",
                    "infinigen": "download_groot_assets.py", "sketchfab": "download_groot_assets.py",
                    "lightwheel": "download_groot_assets.py"}
_RECEPTACLES = {"plate", "bowl", "tray", "cutting_board", "placemat", "basket", "cardboard_box", "pan", "pot",
                "baking_sheet", "dish_rack", "plate_rack", "tupperware"}
_FLAT = {"plate", "cutting_board", "placemat", "tray", "baking_sheet"}
_TIERED = {"tiered_basket", "tiered_shelf", "large_shelf", "cell_shelf", "bookshelf"}
_INSTANCE_SCALES = (0.7, 0.85, 1.0, 1.15)  # size variety; the smallest fits tight max_size limits


def package_dir() -> Path:
    """The installed ``robocasa_gr1`` package folder (found without importing it)."""
    import importlib.util

    spec = importlib.util.find_spec("robocasa_gr1")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("robocasa_gr1 is not installed in this interpreter (pip install praxis-robocasa-gr1==0.2.0)")
    return Path(list(spec.submodule_search_locations)[0])


def default_root() -> Path:
    """Where RoboCasa reads its assets: ``robocasa_gr1/models/assets``."""
    return package_dir() / "models" / "assets"


# --- what RoboCasa needs -------------------------------------------------------------------------------
def referenced_textures(pkg: Path) -> list[str]:
    """Texture paths (relative to the asset root) named in the package's Python, YAML and XML files."""
    found = set()
    for path in pkg.rglob("*"):
        if path.suffix in (".py", ".yaml", ".xml") and path.is_file():
            found.update(m.group(0) for m in _TEXTURE_RE.finditer(path.read_text(errors="replace")))
    return sorted(found)


def _compiler_dirs(root: ET.Element) -> tuple[str, str]:
    compiler = root.find("compiler")
    meshdir = compiler.get("meshdir", "") if compiler is not None else ""
    texturedir = compiler.get("texturedir", "") if compiler is not None else ""
    return meshdir, texturedir


def fixture_files(assets: Path) -> list[Path]:
    return sorted(p for p in (assets / "fixtures").rglob("*.xml") if p.is_file())


def referenced_meshes(xml: Path, tag: str = "mesh") -> list[tuple[ET.Element, Path]]:
    """``(element, absolute file)`` of every ``mesh`` (or ``texture``) asset an MJCF file names."""
    try:
        root = ET.parse(xml).getroot()
    except ET.ParseError:
        return []
    meshdir, texturedir = _compiler_dirs(root)
    folder = meshdir if tag == "mesh" else texturedir
    out = []
    for element in root.iter(tag):
        file = element.get("file")
        if file:
            out.append((element, (xml.parent / folder / file).resolve()))
    return out


def object_folders() -> list[tuple[str, str, str, bool]]:
    """``(category, registry, folder relative to objects/, graspable)`` of every object category."""
    import contextlib
    import io

    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        from robocasa_gr1.models.objects.kitchen_objects import OBJ_CATEGORIES
    import copy

    out = []
    for name, spec in copy.deepcopy(OBJ_CATEGORIES).items():
        # kitchen_object_utils turns this table into ObjCat instances at import; read the raw form if still raw
        for registry in REGISTRY_FOLDERS:
            entry = spec.get(registry) if isinstance(spec, dict) else None
            if entry is None:
                continue
            if not isinstance(entry, dict):  # already an ObjCat
                folders = [f"{REGISTRY_FOLDERS[registry]}/{name}"]
                graspable = bool(getattr(entry, "graspable", False))
            else:
                folders = entry.get("model_folders") or [f"{REGISTRY_FOLDERS[registry]}/{name}"]
                graspable = bool(spec.get("graspable", entry.get("graspable", False)))
            for folder in folders:
                out.append((name, registry, folder, graspable))
    return sorted(set(out))


def check(assets: Path | None = None) -> dict:
    """What is missing under ``assets`` (default: the package's asset root).

    Returns:
        ``{"root", "missing_registries", "missing_textures", "missing_meshes",
        "stand_in": bool, "complete": bool}``; lists are capped at 20 names
        with ``*_count`` the full counts.
    """
    pkg = package_dir()
    assets = (Path(assets) if assets is not None else default_root()).resolve()
    registries = [r for r, folder in REGISTRY_FOLDERS.items() if not (assets / "objects" / folder).is_dir()]
    textures = [t for t in referenced_textures(pkg) if not (assets / t).is_file()]
    meshes = []
    for xml in fixture_files(assets):
        for tag in ("mesh", "texture"):
            for _, file in referenced_meshes(xml, tag):
                # a reference that leaves the asset root is a dead link in the package itself, not an asset
                if not file.is_file() and file.is_relative_to(assets.resolve()):
                    meshes.append(str(file.relative_to(assets.resolve())))
    meshes = sorted(set(meshes))
    return {
        "root": str(assets),
        "missing_registries": registries,
        "missing_textures": textures[:20], "missing_textures_count": len(textures),
        "missing_meshes": meshes[:20], "missing_meshes_count": len(meshes),
        "stand_in": (assets / MARKER).is_file(),
        "complete": not (registries or textures or meshes),
    }


# --- writers -------------------------------------------------------------------------------------------
def _colour(name: str) -> tuple[int, int, int]:
    hints = {"white": (235, 235, 230), "black": (25, 25, 25), "gray": (128, 128, 128), "grey": (128, 128, 128),
             "wood": (150, 105, 65), "marble": (215, 215, 210), "brick": (160, 70, 50), "metal": (170, 172, 178),
             "blue": (70, 100, 160), "green": (80, 140, 80), "red": (170, 50, 40), "steel": (175, 178, 182)}
    lower = name.lower()
    for hint, rgb in hints.items():
        if hint in lower:
            return rgb
    digest = hashlib.sha1(name.encode()).digest()
    return tuple(60 + b % 160 for b in digest[:3])


def _png(rgb: tuple[int, int, int], size: int = 8) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    row = b"\x00" + bytes(rgb) * size
    raw = zlib.compress(row * size)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", size, size, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", raw) + chunk(b"IEND", b""))


def _boxes_obj(boxes: list[tuple[list[float], list[float]]]) -> str:
    """A Wavefront OBJ of axis-aligned boxes ``(centre, half-size)`` with outward faces."""
    lines, base = ["# nowwam stand-in mesh (boxes)"], 0
    faces = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    for (cx, cy, cz), (hx, hy, hz) in boxes:
        for sx in (-1, 1):
            for sy in (-1, 1):
                for sz in (-1, 1):
                    lines.append(f"v {cx + sx * hx:.6f} {cy + sy * hy:.6f} {cz + sz * hz:.6f}")
        for a, b, c, d in faces:
            # vertex k = base + (sx, sy, sz) index in the loop order above (1-based)
            lines.append(f"f {base + a} {base + b} {base + c} {base + d}")
        base += 8
    return "\n".join(lines) + "\n"


def _floats(text: str | None, n: int, default: float) -> list[float]:
    values = [float(x) for x in (text or "").split()] if text else []
    return (values + [default] * n)[:n] if len(values) != 1 else values * n


def _mesh_boxes(root: ET.Element, mesh_name: str, mesh_scale: list[float]) -> list:
    """Boxes of the collision geoms of the body whose visual geoms use ``mesh_name``, in mesh coordinates."""
    parents = {child: parent for parent in root.iter() for child in parent}
    for geom in root.iter("geom"):
        if geom.get("mesh") != mesh_name:
            continue
        body = parents.get(geom)
        offset = _floats(geom.get("pos"), 3, 0.0)
        boxes = []
        for other in list(body) if body is not None else []:
            if other.tag != "geom" or other.get("type") != "box" or other.get("quat") or other.get("euler"):
                continue
            if other.get("class") != "collision" and other.get("group", "0") != "0":
                continue
            pos, size = _floats(other.get("pos"), 3, 0.0), _floats(other.get("size"), 3, 0.01)
            boxes.append(([(p - o) / s for p, o, s in zip(pos, offset, mesh_scale)],
                          [abs(h / s) for h, s in zip(size, mesh_scale)]))
        if boxes:
            return boxes
    return [([0.0, 0.0, 0.0], [0.01 / abs(s) for s in mesh_scale])]


def _object_xml(name: str, category: str, kind: str, scale: float) -> str:
    r, g, b = (c / 255 for c in _colour(category))
    rgba = f"{r:.3f} {g:.3f} {b:.3f} 1"
    geoms: list[str] = []

    def box(gname: str, pos, size, visual_too: bool = True, group: str = "0") -> None:
        p, s = " ".join(f"{v:.4f}" for v in pos), " ".join(f"{v:.4f}" for v in size)
        geoms.append(f'<geom name="{gname}" type="box" pos="{p}" size="{s}" group="{group}" rgba="{rgba}"/>')
        if visual_too:
            geoms.append(f'<geom name="{gname}_vis" type="box" pos="{p}" size="{s}" group="1" contype="0" '
                         f'conaffinity="0" rgba="{rgba}"/>')

    if kind == "tiered":
        hx, hy, level = 0.12 * scale, 0.09 * scale, 0.16 * scale
        box("base", (0, 0, -level / 2), (hx, hy, 0.008))
        box("shelf", (0, 0, level / 2), (hx, hy, 0.008))
        box("back", (0, hy - 0.006, 0), (hx, 0.006, level / 2))
        for i, z in enumerate((-level / 2 + 0.008 + 0.05 * scale, level / 2 + 0.008 + 0.05 * scale)):
            # success regions (RoboCasa reads ./body/body/geom named spawn_*); visual group, no contact
            geoms.append(f'<geom name="spawn_{i}" type="box" pos="0 0 {z:.4f}" size="{hx * 0.9:.4f} {hy * 0.8:.4f} '
                         f'{0.05 * scale:.4f}" group="1" contype="0" conaffinity="0" rgba="0 0 0 0"/>')
        bottom, top, radius = -level / 2 - 0.008, level / 2 + 0.008 + 0.1 * scale, (hx, hy)
    elif kind == "receptacle":
        hx = hy = 0.09 * scale
        flat = category in _FLAT
        box("base", (0, 0, 0), (hx, hy, 0.008))
        rim = 0.0 if flat else 0.025 * scale
        if rim:
            box("rim_x0", (-hx, 0, rim), (0.005, hy, rim))
            box("rim_x1", (hx, 0, rim), (0.005, hy, rim))
            box("rim_y0", (0, -hy, rim), (hx, 0.005, rim))
            box("rim_y1", (0, hy, rim), (hx, 0.005, rim))
        bottom, top, radius = -0.008, max(0.008, 2 * rim), (hx, hy)
    else:
        rad, half = 0.028 * scale, 0.045 * scale
        geoms.append(f'<geom name="body" type="cylinder" size="{rad:.4f} {half:.4f}" group="0" rgba="{rgba}"/>')
        geoms.append(f'<geom name="body_vis" type="cylinder" size="{rad:.4f} {half:.4f}" group="1" contype="0" '
                     f'conaffinity="0" rgba="{rgba}"/>')
        bottom, top, radius = -half, half, (rad, rad)
    inner = "\n        ".join(geoms)
    return f"""<mujoco model="{name}">
  <!-- nowwam STAND-IN object ({kind}) for category {category}: not a RoboCasa asset -->
  <asset/>
  <worldbody>
    <body>
      <body name="object">
        {inner}
      </body>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 {bottom:.4f}" name="bottom_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="0 0 {top:.4f}" name="top_site"/>
      <site rgba="0 0 0 0" size="0.005" pos="{radius[0]:.4f} {radius[1]:.4f} 0" name="horizontal_radius_site"/>
    </body>
  </worldbody>
</mujoco>
"""


class _Writer:
    def __init__(self, root: Path, previous: dict):
        self.root, self.written, self.skipped = root, list(previous.get("written", [])), 0
        self.patched = list(previous.get("patched", []))
        self._ours = set(self.written)

    def ours(self, path: Path) -> bool:
        return str(path.resolve().relative_to(self.root)) in self._ours

    def write(self, path: Path, data: bytes | str) -> bool:
        if path.exists():  # never overwrite: a real asset, or one written before
            self.skipped += 1
            return False
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".tmp{os.getpid()}")
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
        rel = str(path.resolve().relative_to(self.root))
        self.written.append(rel)
        self._ours.add(rel)
        return True


def _write_marker(root: Path, writer: _Writer, counts: dict) -> None:
    marker = {
        "what": "nowwam STAND-IN RoboCasa assets: primitive objects, flat textures, box fixture meshes. "
                "Results obtained with them are not comparable with published RoboCasa scores.",
        "version": MARKER_VERSION,
        "generated_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "counts": counts,
        "written": sorted(set(writer.written)),
        "patched": sorted(set(writer.patched)),
    }
    tmp = root / (MARKER + ".tmp")
    tmp.write_text(json.dumps(marker, indent=1))
    os.replace(tmp, root / MARKER)


def generate(assets: Path | None = None, *, per_category: int = 4, progress: bool = True) -> dict:
    """Write the stand-in assets under ``assets`` (default: the package's asset root); see the module doc.

    Returns:
        counts of what was written (``textures``, ``meshes``, ``objects``,
        ``patched``) and ``skipped`` (files that already existed).
    """
    if not 1 <= per_category <= len(_INSTANCE_SCALES):
        raise ValueError(f"per_category must be in 1..{len(_INSTANCE_SCALES)}, got {per_category}")
    pkg = package_dir()
    root = (Path(assets) if assets is not None else default_root()).resolve()
    root.mkdir(parents=True, exist_ok=True)
    marker_path = root / MARKER
    previous = json.loads(marker_path.read_text()) if marker_path.is_file() else {}
    writer = _Writer(root, previous)
    counts = {"textures": 0, "meshes": 0, "objects": 0, "patched": 0}

    def say(text: str) -> None:
        if progress:
            print(f"[stand-in assets] {text}", file=sys.stderr, flush=True)

    for rel in referenced_textures(pkg):
        counts["textures"] += writer.write(root / rel, _png(_colour(Path(rel).stem)))
    say(f"textures: {counts['textures']} written")

    for xml in fixture_files(root):
        tree = ET.parse(xml)
        xml_root = tree.getroot()
        wrote_here = False
        for mesh, file in referenced_meshes(xml):
            if file.exists():
                continue
            scale = _floats(mesh.get("scale"), 3, 1.0)
            scale = [s if abs(s) > 1e-9 else 1.0 for s in scale]
            boxes = _mesh_boxes(xml_root, mesh.get("name", ""), scale)
            if file.is_relative_to(root.resolve()):
                wrote_here |= writer.write(file, _boxes_obj(boxes))
                counts["meshes"] += 1
        for texture, file in referenced_meshes(xml, "texture"):
            if not file.exists() and file.is_relative_to(root.resolve()):
                counts["textures"] += writer.write(file, _png(_colour(xml.parent.name + file.stem)))
        shell = [g for g in xml_root.iter("geom") if g.get("shellinertia") == "true" and g.get("type") == "mesh"]
        if wrote_here and shell:
            # MuJoCo 3.3.1 refuses shellinertia on these mesh geoms; patch only files whose meshes are ours
            backup = xml.with_name(xml.name + ".nowwam-orig")
            if not backup.exists():
                backup.write_bytes(xml.read_bytes())
            for geom in shell:
                del geom.attrib["shellinertia"]
            tmp = xml.with_name(xml.name + ".tmp")
            tree.write(tmp, encoding="unicode")
            os.replace(tmp, xml)
            writer.patched.append(str(xml.relative_to(root)))
            counts["patched"] += 1
    say(f"fixture meshes: {counts['meshes']} written, {counts['patched']} fixture file(s) patched (shellinertia)")

    folders = object_folders()
    for category, _registry, folder, graspable in folders:
        base = root / "objects" / folder
        existing = [p for p in base.rglob("model.xml")] if base.is_dir() else []
        if any(not writer.ours(p) for p in existing):
            continue  # real models of this category: leave the folder alone
        if category in _TIERED:
            kind = "tiered"
        elif category in _RECEPTACLES or not graspable and category not in _TIERED and category in _RECEPTACLES:
            kind = "receptacle"
        else:
            kind = "object"
        for i in range(per_category):
            name = f"{category}_standin_{i}"
            counts["objects"] += writer.write(base / name / "model.xml", _object_xml(name, category, kind, _INSTANCE_SCALES[i]))
    # object models some tasks name by path
    for path in sorted({m.group(0) for p in pkg.rglob("*.py") for m in _OBJECT_XML_RE.finditer(p.read_text(errors="replace"))}):
        parts = path.split("/")
        category = parts[2]
        kind = "tiered" if category in _TIERED else "receptacle" if category in _RECEPTACLES else "object"
        counts["objects"] += writer.write(root / path, _object_xml(parts[3], category, kind, 1.0))
    for folder in REGISTRY_FOLDERS.values():
        (root / "objects" / folder).mkdir(parents=True, exist_ok=True)
    say(f"objects: {counts['objects']} written over {len(folders)} category folders")
    counts["skipped"] = writer.skipped
    _write_marker(root, writer, counts)
    return counts


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=["check", "generate"])
    parser.add_argument("--root", default=None, help="RoboCasa asset root (default: robocasa_gr1/models/assets)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    result = check(args.root) if args.command == "check" else generate(args.root)
    result = {**result, "seconds": round(time.perf_counter() - start, 2)}
    print(json.dumps(result) if args.json else json.dumps(result, indent=1))
    return 0 if args.command == "generate" or result.get("complete") else 1


if __name__ == "__main__":
    sys.exit(main())
