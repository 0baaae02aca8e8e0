"""nowwam.data reports through ``logging`` (issue 22.3): no prints, and what it decided on the user's behalf is logged."""
from __future__ import annotations

import ast
import logging
from pathlib import Path

import torch

from data_helpers import make_episode, write_lerobot
from nowwam.data import build_cache, load_datasets, load_lerobot

DATA_PACKAGE = Path(__file__).resolve().parents[2] / "nowwam" / "data"


def _gripper_episode(length, seed, values):
    frames = make_episode(length, seed, size=8)
    frames["actions"][:, -1] = torch.tensor(values, dtype=torch.float32)
    return frames


def test_no_module_of_nowwam_data_prints():
    calls = [f"{path.name}:{node.lineno}" for path in sorted(DATA_PACKAGE.glob("*.py"))
             for node in ast.walk(ast.parse(path.read_text())) if isinstance(node, ast.Call)
             and isinstance(node.func, ast.Name) and node.func.id == "print"]
    assert not calls, calls


def test_an_assumed_gripper_convention_is_logged_as_a_warning(tmp_path, caplog):
    pm1 = write_lerobot(tmp_path / "pm1", [(_gripper_episode(4, 0, [-1, -1, 1, 1]), "a")])
    held = write_lerobot(tmp_path / "held", [(_gripper_episode(4, 1, [1, 1, 1, 1]), "b")])
    with caplog.at_level(logging.WARNING, logger="nowwam.data"):
        ds = load_datasets([pm1, held], tmp_path / "out", progress=False)
    assert ds.info["gripper"]["per_source"] == ["pm1", "pm1"]
    (record,) = [r for r in caplog.records if r.name == "nowwam.data.convert"]
    assert record.levelno == logging.WARNING and "assuming 'pm1'" in record.getMessage()
    assert str(held) in record.getMessage()


def test_conversions_and_caches_say_whether_they_were_built_or_reused(tmp_path, caplog, episodes):
    src = write_lerobot(tmp_path / "src", episodes)
    with caplog.at_level(logging.INFO, logger="nowwam.data"):
        load_lerobot(src, tmp_path / "out", progress=False)
        load_lerobot(src, tmp_path / "out", progress=False)
        kw = dict(cache_id="double", dataset_fingerprint="toy", batch_size=4, progress=False)
        build_cache(tmp_path / "caches", torch.arange(6.0).unsqueeze(-1), lambda x: x * 2, **kw)
        build_cache(tmp_path / "caches", torch.arange(6.0).unsqueeze(-1), lambda x: x * 2, **kw)
    messages = [r.getMessage() for r in caplog.records if r.name.startswith("nowwam.data")]
    assert any("converted" in m and str(tmp_path / "out") in m for m in messages), messages
    assert any("reusing the conversion" in m for m in messages), messages
    assert any("built the latent cache" in m for m in messages), messages
    assert any("reusing the latent cache" in m for m in messages), messages
