"""benchmarks/diagnose_rollouts.py: failure classes from logged rollouts, on a real policy in the real simulator."""
import json

import pytest

from bench_tables import table_rows  # noqa: F401  (first: puts benchmarks/ on sys.path)
import diagnose_rollouts as diag  # noqa: E402


def _log(**kw):
    base = {"success": False, "obj_z": [0.1, 0.1, 0.1], "dist": [0.3, 0.2, 0.2], "grip": [-1, -1, -1]}
    return {**base, **kw}


@pytest.mark.parametrize("log, want", [
    (_log(success=True), "success"),
    (_log(), "went elsewhere"),
    (_log(dist=[0.3, 0.06, 0.05]), "stalled open"),  # hovered above the object, never closed
    (_log(dist=[0.3, 0.01, 0.01], grip=[-1, 1, 1]), "grasp missed"),
    (_log(dist=[0.3, 0.01, 0.01], grip=[-1, 1, 1], obj_z=[0.1, 0.25, 0.1]), "dropped"),
    (_log(dist=[0.3, 0.01, 0.01], grip=[-1, 1, 1], obj_z=[0.1, 0.25, 0.25]), "held at timeout"),
])
def test_each_failure_class(log, want):
    assert diag.classify(log) == want


def test_state_lists():
    assert diag.parse_states("49,45,0-2") == [49, 45, 0, 1, 2]
    with pytest.raises(ValueError):
        diag.parse_states("a-b")


@pytest.mark.slow
def test_a_rollout_of_an_untrained_policy_is_logged_and_classified(tmp_path):
    # a random tiny policy in the real LIBERO simulator: it fails, and the log says how
    pytest.importorskip("libero")
    import torch

    from nowwam.data import BoundsNormalize
    from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY
    from nowwam.modules.model import NowWAM
    from nowwam.policy_folder import EncoderSpec, NowWAMPolicy

    torch.manual_seed(0)
    config = {"model": {"chunk_size": 8}, "data": {"normalizer": "minmax"}}
    spec = EncoderSpec(image_size=64, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3))
    norm = BoundsNormalize({ACTION_CHUNK_KEY: (-torch.ones(7), torch.ones(7)), STATE_KEY: (-torch.ones(8), torch.ones(8))})
    folder = tmp_path / "policy"
    NowWAMPolicy.from_parts(NowWAM.from_config(config["model"], text_dim=48), config, spec, norm,
                            gripper="pm1").save_pretrained(folder)
    out = tmp_path / "diag.json"
    assert diag.main([str(folder), "--states", "0", "--max-steps", "16", "--execute", "8", "--out", str(out)]) == 0
    record = json.loads(out.read_text())
    (episode,) = record["episodes"]
    assert episode["steps"] == 16 and len(episode["grip_raw"]) == 16 and episode["class"] in diag.CLASSES
    assert sum(record["summary"]["classes"].values()) == 1
