"""Shared fixtures: tiny models and batches built locally (no downloads)."""
from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from types import ModuleType

import pytest
import torch
from tensordict import TensorDict

from nowwam.modules.backbones import BACKBONES

# The test models are tiny: intra-op threading only adds synchronisation
# overhead (10x slower on a loaded 2-core machine), so run them single-threaded.
torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]


def load_tutorial(name: str) -> ModuleType:
    """``tutorials/<name>.py`` as a module, so its functions and ``main()`` run in the test process."""
    spec = importlib.util.spec_from_file_location(f"{name}_under_test", ROOT / "tutorials" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def train_libero() -> ModuleType:
    """The LIBERO tutorial as a module (no second interpreter start)."""
    return load_tutorial("train_libero")


@pytest.fixture(scope="session")
def robocasa_python() -> str:
    """The RoboCasa interpreter for the simulator tests, built here when absent.

    ``$NOWWAM_ROBOCASA_PYTHON`` when set; otherwise the cached venv of
    :mod:`nowwam.envs.robocasa.venv` (``~/.cache/nowwam/robocasa-venv``), which
    is built with stand-in assets on a fresh machine (about a minute), so
    ``pytest`` alone exercises RoboCasa on CI.
    """
    from nowwam.envs.robocasa.assets import check_assets, missing_assets_message
    from nowwam.envs.robocasa.settings import PYTHON_ENV_VAR
    from nowwam.envs.robocasa.venv import build_robocasa_venv

    python = os.environ.get(PYTHON_ENV_VAR) or str(build_robocasa_venv())
    report = check_assets(python)
    if not report["complete"]:
        pytest.fail(f"${PYTHON_ENV_VAR}={python} lacks RoboCasa assets:\n{missing_assets_message(report)}")
    return python


def pytest_configure(config):
    """The whole suite on several workers: start building the RoboCasa venv now, in the background.

    On a fresh machine (CI) the venv takes a minute or two to build; the first RoboCasa test
    would otherwise build it while the other workers wait on its lock. The build holds the same
    lock (:func:`nowwam.envs.robocasa.venv.build_robocasa_venv`), so a test that needs the venv
    before it is ready waits for it; on a built venv the process only checks its stamp. Only
    for a run of the whole suite (no paths given): a single test file never pays for it.
    """
    import subprocess
    import sys
    import tempfile

    from nowwam.envs.robocasa.settings import PYTHON_ENV_VAR

    whole_suite = getattr(config, "args_source", None) == pytest.Config.ArgsSource.TESTPATHS
    if (os.environ.get("PYTEST_XDIST_WORKER") or not getattr(config.option, "numprocesses", None)
            or not whole_suite or os.environ.get(PYTHON_ENV_VAR)):
        return
    log = tempfile.NamedTemporaryFile("w", prefix="nowwam-robocasa-venv-", suffix=".log", delete=False)
    config._robocasa_venv_build = (subprocess.Popen([sys.executable, "-m", "nowwam.envs.robocasa.venv"],
                                                    stdout=log, stderr=subprocess.STDOUT), log)


def pytest_unconfigure(config):
    build = getattr(config, "_robocasa_venv_build", None)
    if build is not None:
        proc, log = build
        proc.wait()  # never outlive the session; the tests that needed it waited already
        log.close()
        if proc.returncode:
            print(f"\nthe background RoboCasa venv build failed (exit {proc.returncode}); its log: {log.name}")


def pytest_collection_modifyitems(config, items):
    """Order and group the suite for ``pytest -n auto --dist loadgroup`` (the README's test command).

    * A test that uses a module-scoped fixture (a simulator env, a trained run, a spawned
      cluster) joins its module's ``xdist_group``: xdist then runs the module on one worker
      and builds the fixture once, instead of once per worker that draws one of its tests.
    * Slow tests (``@pytest.mark.slow``) go first: the long ones then run while short ones fill
      the other core, rather than leaving one core idle at the end. The order is otherwise
      unchanged, and the same on every worker (xdist requires it).
    Without xdist both only reorder; every test still runs.
    """
    for item in items:
        infos = getattr(item, "_fixtureinfo", None)
        shared = infos is not None and any(
            d.scope == "module" for defs in infos.name2fixturedefs.values() for d in defs)
        if shared and not any(True for _ in item.iter_markers("xdist_group")):
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::", 1)[0]))
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable: slow ones first


@pytest.fixture
def umask():
    """``umask(mask)`` sets the process umask for one test (it is process-wide); the old one comes back after."""
    old = os.umask(0o022)
    os.umask(old)
    yield lambda mask: os.umask(mask)
    os.umask(old)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture(params=sorted(BACKBONES))
def backbone_name(request) -> str:
    """Every registered backbone family; generic tests run once per family."""
    return request.param


def latent_shape(backbone) -> tuple[int, int, int]:
    """A small latent grid in the backbone's native layout."""
    c = backbone.latent_channels
    return (c, 2, 4) if backbone.family == "flux2" else (c, 4, 8)


def make_batch(model, batch: int = 3, text_len: int = 6, valid=(3, 6, 4), with_target: bool = False) -> TensorDict:
    bb = model.backbone
    mask = torch.zeros(batch, text_len, dtype=torch.bool)
    for i, n in enumerate(valid[:batch]):
        mask[i, :n] = True
    text = torch.randn(batch, text_len, bb.text_dim) * mask[..., None]
    data = {
        "observation": {
            "latent": torch.randn(batch, *latent_shape(bb)),
            "state": torch.randn(batch, bb.state_dim),
            "text_embeds": text,
            "text_mask": mask,
        },
        "vla_action": {"chunk": torch.rand(batch, model.chunk_size, model.action_dim) * 2 - 1},
        "action_is_pad": torch.zeros(batch, model.chunk_size, dtype=torch.bool),
    }
    if with_target:
        data["visual_target"] = {"latent": torch.randn(batch, *latent_shape(bb))}
    return TensorDict(data, batch_size=[batch])
