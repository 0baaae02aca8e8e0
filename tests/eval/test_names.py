"""Issue 21 item 7 (eval): names that collide, glob characters in a results name, errors that name their file."""
import json
import sys
from pathlib import Path

import pytest

from nowwam.eval import ConstantChunkPolicy, EvalTask, IncompleteEvaluationError, evaluate, merge_shards
from nowwam.eval.shard import shard_manifest_path

sys.path.insert(0, str(Path(__file__).parent))
from fake_env import fake_env_fn  # noqa: E402

KW = dict(policy=ConstantChunkPolicy(), env_fn=fake_env_fn, progress=False)


def test_slashes_in_names_and_a_dash_category_do_not_collide():
    pairs = [
        (EvalTask("s", 0, name="a/b"), EvalTask("s/a", 0, name="b")),
        (EvalTask("s", 0, name="t", category="-"), EvalTask("s", 0, name="t", category=None)),
        (EvalTask("s", 0, name="t/-/0/0"), EvalTask("s", 0, name="t")),
    ]
    for one, other in pairs:
        assert one.key != other.key, (one, other)
    # the keys of ordinary names are what they always were (resuming old results keeps working)
    assert EvalTask("libero_goal", 3, episode=7).key == "libero/libero_goal/3/-/7/0"
    assert EvalTask("libero_goal", 3, name="put_it", category="light").key == "libero/libero_goal/put_it/light/0/0"


def test_an_evaluation_keeps_every_task_whatever_its_name(tmp_path):
    tasks = [EvalTask("libero_goal", 0, name="a/b", seed=0, options={"max_episode_steps": 2}),
             EvalTask("libero_goal/a", 0, name="b", seed=0, options={"max_episode_steps": 2}),
             EvalTask("libero_goal", 1, name="t", category="-", seed=0, options={"max_episode_steps": 2}),
             EvalTask("libero_goal", 1, name="t", seed=0, options={"max_episode_steps": 2})]
    records = evaluate(tasks, tmp_path / "r.jsonl", **KW)
    assert len(records) == 4 and len({r["key"] for r in records}) == 4


def _shards(results, num=2):
    tasks = [EvalTask("libero_goal", i, name=f"t{i}", seed=i, options={"max_episode_steps": 2}) for i in range(4)]
    for k in range(1, num + 1):
        evaluate(tasks, results, shard=(k, num), **KW)


@pytest.mark.parametrize("name", ["r[1].jsonl", "run*.jsonl", "r?.jsonl", "a[!x].jsonl"])
def test_glob_characters_in_a_results_name_merge(tmp_path, name):
    results = tmp_path / name
    _shards(results)
    assert len(merge_shards(results)) == 4
    assert len(results.read_text().splitlines()) == 4


def test_merge_errors_name_the_file(tmp_path):
    results = tmp_path / "r.jsonl"
    _shards(results)
    manifest = shard_manifest_path(results, 2, 2)
    good = manifest.read_text()
    for bad, what in (("{not json", "not valid JSON"), ("[1, 2]", "not a JSON object"),
                      (json.dumps({k: v for k, v in json.loads(good).items() if k != "keys"}), "lacks 'keys'"),
                      (json.dumps({**json.loads(good), "keys": "abc"}), "'keys'")):
        manifest.write_text(bad)
        with pytest.raises(IncompleteEvaluationError, match=what) as err:
            merge_shards(results)
        assert str(manifest) in str(err.value), bad
    manifest.write_text(good)
    shard = manifest.with_name(manifest.name.replace(".manifest.json", ".jsonl"))
    shard.write_text(shard.read_text() + json.dumps({"suite": "x"}) + "\n")  # a record without its key
    with pytest.raises(IncompleteEvaluationError, match="no 'key'") as err:
        merge_shards(results)
    assert str(shard) in str(err.value)
    # shards of other task lists: the message names the manifests
    _shards(tmp_path / "other.jsonl")
    other = shard_manifest_path(tmp_path / "other.jsonl", 2, 2)
    data = json.loads(other.read_text())
    data["protocol_digest"] = "0" * 64
    other.write_text(json.dumps(data))
    with pytest.raises(IncompleteEvaluationError, match="task lists") as err:
        merge_shards(tmp_path / "other.jsonl")
    assert str(other) in str(err.value)
