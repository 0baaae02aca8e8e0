"""The policy format sits above the method and data layers and below training and evaluation."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import nowwam.policy_folder

ALLOWED = ("nowwam.modules", "nowwam.data", "nowwam.policy_folder", "nowwam.keys", "nowwam.safe_write",
           "nowwam.safe_load", "nowwam.folder_lock", "nowwam._hints", "nowwam.batch_slice", "nowwam.hub_cache")


def test_the_policy_format_imports_only_the_method_data_and_floor_0():
    bad = []
    for path in Path(nowwam.policy_folder.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{path.name}: {n}" for n in names if n.startswith("nowwam") and not n.startswith(ALLOWED)]
    assert not bad, bad


def test_evaluation_loads_a_policy_folder_without_importing_training(tmp_path):
    """So ``python -m nowwam.eval --policy <folder>`` needs no training import (eval may not import training)."""
    code = f"""
import sys, torch
import nowwam.eval
from nowwam.modules.model import NowWAM
from nowwam.policy_folder import EncoderSpec, NowWAMPolicy
spec = EncoderSpec(image_size=32, tiny_text={{"hidden_size": 16, "head_dim": 8}}, text_hidden_layers=(1, 2, 3))
NowWAMPolicy.from_parts(NowWAM.from_config({{"chunk_size": 4}}, text_dim=48), {{"model": {{"chunk_size": 4}}}},
                        spec).save_pretrained({str(tmp_path / 'p')!r})
policy = NowWAMPolicy.from_pretrained({str(tmp_path / 'p')!r})
print(sorted(m for m in sys.modules if m.startswith("nowwam.training")))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=Path(nowwam.policy_folder.__file__).parents[2])
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout
