"""Issue 31 item 2: the tutorial's own evaluation and ``python -m nowwam.eval --policy <its folder>`` score the
same pixels: identical records on the same init states (slow: real LIBERO, 32 px, 2 short episodes)."""
from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

pytest.importorskip("libero")

from nowwam.data import BoundsNormalize  # noqa: E402
from nowwam.eval import read_records  # noqa: E402
from nowwam.eval.__main__ import main  # noqa: E402
from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY  # noqa: E402
from nowwam.modules.encoders.image import LatentEncoderModule  # noqa: E402
from nowwam.modules.encoders.text import TextEncoderModule  # noqa: E402
from nowwam.modules.model import NowWAM  # noqa: E402
from nowwam.modules.policy import NowWAMActor  # noqa: E402
from nowwam.policy_folder import EncoderSpec, NowWAMPolicy  # noqa: E402

pytestmark = pytest.mark.slow

TUTORIALS = Path(__file__).resolve().parents[2] / "tutorials"
SPEC = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3))
EVAL = {"chunk_execute": 3, "protocol": "standard", "precision": "fp32", "render_size": None,
        "liberoplus_task_string": "stripped"}
CONFIG = {"model": {"chunk_size": 4}, "data": {"normalizer": "minmax", "render_reflections": False}, "eval": EVAL}
#: what differs between two runs of one episode by construction: wall time, and where the policy came from
DROP = {"time_s", "run_id", "video"}
POLICY_SOURCE = {"policy", "policy_recipe", "env_fn", "policy_digest"}


def _tutorial():
    spec = importlib.util.spec_from_file_location("_train_libero_agree", TUTORIALS / "train_libero.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _comparable(record):
    out = {k: v for k, v in record.items() if k not in DROP}
    out["setup"] = {k: v for k, v in record["setup"].items() if k not in POLICY_SOURCE}
    return out


def test_the_tutorials_evaluation_and_the_cli_give_identical_records(tmp_path):
    torch.manual_seed(0)
    model = NowWAM.from_config(CONFIG["model"], text_dim=48)
    norm = BoundsNormalize({ACTION_CHUNK_KEY: (-torch.ones(7), 2 * torch.ones(7)), STATE_KEY: (torch.zeros(8), torch.ones(8))})
    folder = tmp_path / "policy"
    NowWAMPolicy.from_parts(model, CONFIG, SPEC, norm, gripper={"convention": "unit", "index": 6}).save_pretrained(folder)
    # the tutorial's path, on the parts the folder holds (what its run evaluated before exporting them)
    loaded = NowWAMPolicy.from_pretrained(folder)
    image = next(m for m in loaded.modules() if isinstance(m, LatentEncoderModule))
    text = next(m for m in loaded.modules() if isinstance(m, TextEncoderModule))
    actor = next(m for m in loaded.modules() if isinstance(m, NowWAMActor))
    args = SimpleNamespace(image_size=32, suite="libero_goal", tasks=[0], eval_episodes=2, max_steps="8",
                           full_render=False, train_init_states=None)
    cfg = SimpleNamespace(eval=SimpleNamespace(**EVAL))
    tutorial = _tutorial().evaluate_policy(args, actor.model, image.encoder, text.encoder, actor.normalizer,
                                           tmp_path / "tutorial", gripper={"convention": "unit", "index": 6}, cfg=cfg)
    results = tmp_path / "cli" / "r.jsonl"
    assert main(["--results", str(results), "--policy", str(folder), "--suites", "libero_goal", "--task-ids", "0",
                 "--episodes", "2", "--seed", "1000", "--max-steps", "8", "--no-progress"]) == 0
    cli = read_records(results)
    assert len(tutorial) == len(cli) == 2 and all(r["error"] is None for r in tutorial + cli)
    assert tutorial[0]["setup"]["env_options"]["render_size"] == 32  # a 32-px policy renders at 32 (LIBERO's rule)
    assert [_comparable(r) for r in tutorial] == [_comparable(r) for r in cli]
