"""RoboCasa assets from the user's side: check them, name what is missing, write stand-ins.

The work is done by ``_assets.py`` run with the RoboCasa interpreter (it
needs ``robocasa_gr1``); this module runs it and turns its report into
:class:`MissingRoboCasaAssetsError`. Command line (from the user's environment)::

    python -m nowwam.envs.robocasa.assets check    [--python PY] [--root DIR]
    python -m nowwam.envs.robocasa.assets generate [--python PY] [--root DIR]

``generate`` writes STAND-IN assets (see ``_assets.py``): every evaluation
record made with them carries ``stand_in_assets: true`` and every report says
so; such scores are not comparable with published RoboCasa results.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from nowwam.envs.robocasa.settings import ASSETS_ENV_VAR, PYTHON_ENV_VAR, robocasa_assets, robocasa_python

__all__ = ["ASSET_SCRIPT", "MissingRoboCasaAssetsError", "check_assets", "generate_stand_in_assets", "main",
           "missing_assets_message"]

#: the standalone checker / generator run by the RoboCasa interpreter
ASSET_SCRIPT = Path(__file__).with_name("_assets.py")


class MissingRoboCasaAssetsError(FileNotFoundError):
    """RoboCasa's assets (textures, fixture meshes, object models) are not where it reads them."""


def missing_assets_message(report: dict[str, Any]) -> str:
    """A message naming what is missing and how to get real (or stand-in) assets.

    Examples:
        >>> text = missing_assets_message({"root": "/a", "missing_registries": ["objaverse"], "missing_textures": [],
        ...     "missing_textures_count": 0, "missing_meshes": ["fixtures/x.obj"], "missing_meshes_count": 1})
        >>> "objects/objaverse" in text and "fixtures/x.obj" in text and "download_kitchen_assets" in text
        True
    """
    root = report.get("root", "?")
    lines = [f"RoboCasa assets are missing under {root}:"]
    registries = report.get("missing_registries", [])
    if registries:
        folders = {"aigen": "aigen_objs"}
        lines.append("  object registries: " + ", ".join(f"objects/{folders.get(r, r)}" for r in registries))
    for kind in ("textures", "meshes"):
        names, count = report.get(f"missing_{kind}", []), report.get(f"missing_{kind}_count", 0)
        if count:
            more = f" (and {count - len(names)} more)" if count > len(names) else ""
            lines.append(f"  {count} {'fixture meshes/textures' if kind == 'meshes' else 'textures'}: "
                         + ", ".join(names[:5]) + more)
    lines += [
        "Real assets (internet; several GB), with the RoboCasa interpreter:",
        "  <robocasa python> -m robocasa_gr1.scripts.download_kitchen_assets   (textures, fixtures, objaverse, aigen)",
        "  <robocasa python> -m robocasa_gr1.scripts.download_groot_assets     (sketchfab, lightwheel, infinigen objects)",
        f"  or point ${ASSETS_ENV_VAR} (assets=) at a folder that holds them.",
        "Offline / CI: stand-in assets (primitive objects; scores NOT comparable with published ones):",
        "  python -m nowwam.envs.robocasa.assets generate",
    ]
    return "\n".join(lines)


def _run(command: str, python: str | os.PathLike | None, root: str | os.PathLike | None, timeout: float) -> dict:
    python = robocasa_python(python)
    root = robocasa_assets(root)
    args = [python, str(ASSET_SCRIPT), command, "--json"] + (["--root", str(root)] if root else [])
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    try:
        done = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env)
    except FileNotFoundError as err:
        raise FileNotFoundError(f"RoboCasa interpreter {python!r} not found ({err}); set ${PYTHON_ENV_VAR}") from None
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if not lines:
        raise RuntimeError(f"{python} {ASSET_SCRIPT.name} {command} failed (exit {done.returncode}):\n{done.stderr[-3000:]}")
    return json.loads(lines[-1])


def check_assets(python: str | os.PathLike | None = None, root: str | os.PathLike | None = None,
                 *, timeout: float = 120.0) -> dict[str, Any]:
    """What RoboCasa lacks under its asset root (see ``_assets.check``); ``stand_in`` says whether stand-ins are there."""
    return _run("check", python, root, timeout)


def generate_stand_in_assets(python: str | os.PathLike | None = None, root: str | os.PathLike | None = None,
                             *, timeout: float = 600.0) -> dict[str, Any]:
    """Write stand-in assets where RoboCasa reads them (never over existing files); returns the counts."""
    return _run("generate", python, root, timeout)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nowwam.envs.robocasa.assets", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", choices=["check", "generate"])
    parser.add_argument("--python", default=None, help=f"RoboCasa interpreter (default: ${PYTHON_ENV_VAR} or the cached venv)")
    parser.add_argument("--root", default=None, help=f"RoboCasa asset folder (default: ${ASSETS_ENV_VAR} or the package's)")
    args = parser.parse_args(argv)
    try:
        report = (check_assets if args.command == "check" else generate_stand_in_assets)(args.python, args.root)
    except (FileNotFoundError, RuntimeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.command == "check":
        if report["complete"]:
            print(f"RoboCasa assets complete under {report['root']}" + (" (STAND-INS)" if report["stand_in"] else ""))
            return 0
        print(missing_assets_message(report), file=sys.stderr)
        return 1
    print(f"stand-in assets written: {json.dumps({k: report[k] for k in ('textures', 'meshes', 'objects', 'patched', 'skipped')})}"
          f" in {report['seconds']} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
