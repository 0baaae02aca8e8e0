"""Loading a run folder says what does not match instead of dumping every tensor."""
import json

import pytest
import torch

from nowwam.training.bundle import EncoderSpec, load_policy_bundle, write_policy_bundle
from tests.training.toy_run import make_trainer

SPEC = EncoderSpec(text_hidden_layers=(1, 2, 3), tiny_text={"hidden_size": 16, "head_dim": 8, "max_length": 32})


@pytest.fixture
def run_dir(tmp_path):
    trainer = make_trainer(str(tmp_path), steps=1, ckpt_every=1)
    trainer.train()
    write_policy_bundle(tmp_path, trainer.cfg, SPEC)
    return tmp_path


def test_a_run_folder_loads_back(run_dir):
    policy, info = load_policy_bundle(run_dir)
    assert info["checkpoint"].name == "step_00000001.pt"


def test_a_model_config_mismatch_is_named_before_loading_weights(run_dir):
    meta = json.loads((run_dir / "policy.json").read_text())
    meta["config"]["model"]["expert_width"] = 64
    (run_dir / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError) as err:
        load_policy_bundle(run_dir)
    msg = str(err.value)
    assert "model.expert_width: 32 (checkpoint) vs 64 (policy.json)" in msg and len(msg) < 600, msg


def test_weights_that_do_not_fit_are_summarised(run_dir):
    ckpt = run_dir / "checkpoints" / "step_00000001.pt"
    state = torch.load(ckpt, weights_only=True)
    state.pop("config")  # an older checkpoint without its config: only the weights tell
    state["ema"] = None
    state["loss"] = {k: (v[:1] if v.ndim else v) for k, v in state["loss"].items()}
    torch.save(state, ckpt)
    with pytest.raises(ValueError) as err:
        load_policy_bundle(run_dir)
    msg = str(err.value)
    assert "of another shape" in msg and "more)" in msg and len(msg) < 2000, msg


def test_a_checkpoint_without_loss_weights_gives_a_clear_error(run_dir):
    ckpt = run_dir / "checkpoints" / "step_00000001.pt"
    torch.save({"step": 1}, ckpt)
    with pytest.raises(KeyError, match="holds no 'loss' weights"):
        load_policy_bundle(run_dir)


def test_training_imports_nothing_from_eval():
    """Issue 22.1: the bundle reached up into ``eval`` for a two-line gripper wrapper."""
    import ast
    from pathlib import Path

    import nowwam.training

    arrows = []
    for path in Path(nowwam.training.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            arrows += [f"{path.name}: {n}" for n in names if n == "nowwam.eval" or n.startswith("nowwam.eval.")]
    assert not arrows, arrows
