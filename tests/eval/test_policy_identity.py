"""Issue 21 item 4: records and shard manifests say which weights ran; merge refuses shards of two policies.

Before, two trainings evaluated at the same relative checkpoint path (the same setup
string) merged into one table.
"""
import json
import logging
import sys
from pathlib import Path

import pytest
import torch

from nowwam.eval import (
    ConstantChunkPolicy,
    EvalTask,
    IncompleteEvaluationError,
    SetupMismatchError,
    WorkerStartupError,
    evaluate,
    merge_shards,
)
from nowwam.eval.identity import weights_digest
from nowwam.eval.shard import shard_manifest_path, shard_results_path

sys.path.insert(0, str(Path(__file__).parent))
from fake_env import fake_env_fn, unseeded_policy_factory  # noqa: E402

SETUP = {"checkpoint": "checkpoints/step_00001000.pt"}  # what two trainings share


def _tasks():
    return [EvalTask("libero_goal", i, name=f"t{i}", seed=i, options={"max_episode_steps": 3}) for i in range(4)]


def _policy(gripper):
    action = torch.zeros(7)
    action[-1] = gripper
    return ConstantChunkPolicy(action)


def _run(results, shard, policy, **kw):
    return evaluate(_tasks(), results, policy=policy, env_fn=fake_env_fn, progress=False, setup=SETUP, shard=shard, **kw)


def test_records_and_manifests_carry_the_policy_digest_and_run_id(tmp_path):
    results = tmp_path / "r.jsonl"
    policy = _policy(-1.0)
    records = _run(results, (1, 2), policy)
    manifest = json.loads(shard_manifest_path(results, 1, 2).read_text())
    assert manifest["policy_digest"] == weights_digest(policy) == records[0]["setup"]["policy_digest"]
    assert manifest["run_id"] == records[0]["run_id"] and len(manifest["run_id"]) == 16
    second = _run(results, (2, 2), _policy(-1.0))  # another copy of the same weights: the same run
    assert second[0]["run_id"] == records[0]["run_id"]
    assert len(merge_shards(results)) == 4


def test_merge_refuses_shards_of_different_policies_with_one_setup_string(tmp_path):
    results = tmp_path / "r.jsonl"
    _run(results, (1, 2), _policy(-1.0))
    _run(results, (2, 2), _policy(1.0))  # another training, same relative checkpoint path
    with pytest.raises(IncompleteEvaluationError, match=r"different policies.*shard 1.*shard 2") as err:
        merge_shards(results)
    assert str(shard_manifest_path(results, 2, 2)) in str(err.value)
    assert not results.exists()


def test_resuming_with_other_weights_is_a_changed_setup(tmp_path):
    results = tmp_path / "r.jsonl"
    _run(results, None, _policy(-1.0))
    with pytest.raises(SetupMismatchError, match="policy_digest"):
        _run(results, None, _policy(1.0))


def _strip_identity(results, shard, num):
    # what an older nowwam wrote: no digest in the manifest or in the records' setups
    manifest = shard_manifest_path(results, shard, num)
    data = json.loads(manifest.read_text())
    manifest.write_text(json.dumps({k: v for k, v in data.items() if k not in ("policy_digest", "run_id")}))
    path = shard_results_path(results, shard, num)
    records = [json.loads(line) for line in path.read_text().splitlines()]
    for record in records:
        record.pop("run_id", None)
        record["setup"].pop("policy_digest", None)
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def test_old_shards_without_a_digest_are_not_merged_with_new_ones(tmp_path, caplog):
    results = tmp_path / "r.jsonl"
    _run(results, (1, 2), _policy(-1.0))
    _run(results, (2, 2), _policy(-1.0))
    _strip_identity(results, 1, 2)
    with pytest.raises(IncompleteEvaluationError, match=r"shard\(s\) \[1\] carry no policy digest"):
        merge_shards(results)
    _strip_identity(results, 2, 2)  # all old: merged as before, with a warning that nothing was checked
    with caplog.at_level(logging.WARNING, logger="nowwam.eval.shard"):
        assert len(merge_shards(results)) == 4
    assert "no policy digest" in caplog.text


def test_workers_that_build_other_weights_stop_the_run(tmp_path):
    # the workers' own digests are the run's: no copy of the policy is built in this process
    records = evaluate(_tasks(), tmp_path / "ok.jsonl", policy_fn=ConstantChunkPolicy, env_fn=fake_env_fn,
                       num_workers=2, progress=False)
    assert records[0]["setup"]["policy_digest"] == weights_digest(ConstantChunkPolicy())
    with pytest.raises(WorkerStartupError, match="different weights"):
        evaluate(_tasks(), tmp_path / "r.jsonl", policy_fn=unseeded_policy_factory, env_fn=fake_env_fn,
                 num_workers=2, progress=False)
    assert not (tmp_path / "r.jsonl").exists() or (tmp_path / "r.jsonl").read_text() == ""
    with pytest.raises(WorkerStartupError, match="other weights"):  # a digest given: each worker is checked
        evaluate(_tasks(), tmp_path / "r.jsonl", policy_fn=unseeded_policy_factory, env_fn=fake_env_fn,
                 num_workers=1, progress=False, policy_digest=weights_digest(ConstantChunkPolicy()))
