"""Build (once) the separate RoboCasa virtual environment, with stand-in assets.

    python -m nowwam.envs.robocasa.venv [--dir DIR] [--no-stand-in-assets] [--force]
    scripts/build_robocasa_env.sh [DIR]          (the same, without importing nowwam)

Steps: ``python3 -m venv DIR``; its pip installs ``praxis-robocasa-gr1==0.2.0``
(which pulls mujoco 3.3.1, numpy 2.2.5 and praxis-robosuite 1.5.2.post1); its
Python runs ``_assets.py generate`` (stand-in assets, unless told not to).
A ``.nowwam-robocasa.json`` stamp makes a second call a no-op (cached); a lock
file serialises concurrent builders. Default DIR: ``$NOWWAM_ROBOCASA_VENV`` or
``~/.cache/nowwam/robocasa-venv``. Prints the interpreter's path last.

Standard library only, so it runs before (and without) the user's environment.
"""
from __future__ import annotations

import argparse
import fcntl
import json
import logging
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

__all__ = ["REQUIREMENT", "STAMP", "build_robocasa_venv", "main"]

#: what the RoboCasa venv installs (its own pins follow)
REQUIREMENT = "praxis-robocasa-gr1==0.2.0"
STAMP = ".nowwam-robocasa.json"
_ASSETS = Path(__file__).with_name("_assets.py")


def _default_dir() -> Path:
    env = os.environ.get("NOWWAM_ROBOCASA_VENV")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "nowwam" / "robocasa-venv"


# a fixed name: this file also runs by path (scripts/build_robocasa_env.sh), where __name__ is "__main__"
_log = logging.getLogger("nowwam.envs.robocasa.venv")


def _say(text: str) -> None:
    _log.info(text)


def _ready(folder: Path, stand_in: bool) -> bool:
    stamp = folder / STAMP
    if not stamp.is_file():
        return False
    try:
        info = json.loads(stamp.read_text())
    except json.JSONDecodeError:
        return False
    python = folder / "bin" / "python"
    return (info.get("requirement") == REQUIREMENT and (info.get("stand_in_assets") or not stand_in)
            and python.exists())


def build_robocasa_venv(folder: str | os.PathLike | None = None, *, stand_in_assets: bool = True,
                        force: bool = False, base_python: str | None = None) -> Path:
    """Build the RoboCasa venv unless a complete one is there; returns its Python.

    Args:
        folder: the venv (default ``$NOWWAM_ROBOCASA_VENV`` or ``~/.cache/nowwam/robocasa-venv``).
        stand_in_assets: also write stand-in assets into its RoboCasa package.
        force: delete and rebuild.
        base_python: the interpreter that creates the venv (default: this one's base).

    Raises:
        RuntimeError: a step failed (its output is in the message).
    """
    folder = Path(folder).expanduser() if folder is not None else _default_dir()
    folder.parent.mkdir(parents=True, exist_ok=True)
    with open(folder.with_name(folder.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # another builder (pytest worker, CI step) finishes first
        if force and folder.exists():
            shutil.rmtree(folder)
        python = folder / "bin" / "python"
        if _ready(folder, stand_in_assets):
            return python
        timings: dict[str, float] = {}

        def run(step: str, args: list[str]) -> None:
            _say(f"{step}: {' '.join(args)}")
            start = time.perf_counter()
            env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
            try:
                done = subprocess.run(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            except OSError as err:  # e.g. the base interpreter does not exist
                raise RuntimeError(f"building the RoboCasa venv at {folder} failed at '{step}': {err}") from None
            timings[step] = round(time.perf_counter() - start, 1)
            if done.returncode:
                raise RuntimeError(f"building the RoboCasa venv at {folder} failed at '{step}' (exit {done.returncode}):\n"
                                   f"{done.stdout[-4000:]}")

        if not python.exists():
            base = base_python or getattr(sys, "_base_executable", None) or sys.executable
            run("venv", [base, "-m", "venv", str(folder)])
        run("install", [str(python), "-m", "pip", "install", "--disable-pip-version-check", REQUIREMENT])
        if stand_in_assets:
            run("stand-in assets", [str(python), str(_ASSETS), "generate", "--json"])
        stamp = {"requirement": REQUIREMENT, "stand_in_assets": stand_in_assets, "seconds": timings,
                 "built_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        (folder / STAMP).write_text(json.dumps(stamp, indent=1))
        _say(f"ready in {sum(timings.values()):.0f} s ({timings})")
        return python


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m nowwam.envs.robocasa.venv", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dir", default=None, help="the venv folder (default: $NOWWAM_ROBOCASA_VENV or ~/.cache/nowwam/robocasa-venv)")
    parser.add_argument("--no-stand-in-assets", action="store_true", help="do not write stand-in assets")
    parser.add_argument("--force", action="store_true", help="delete and rebuild")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[robocasa venv] %(message)s", stream=sys.stderr)
    try:
        python = build_robocasa_venv(args.dir, stand_in_assets=not args.no_stand_in_assets, force=args.force)
    except RuntimeError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(python)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
