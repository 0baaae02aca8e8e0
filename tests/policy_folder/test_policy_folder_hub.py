"""The one policy format on the hub's code paths, offline: a hub id is a hub id, a folder a folder."""
from __future__ import annotations

import json
import shutil

import pytest
import torch
from tensordict import TensorDict

from nowwam.data import BoundsNormalize
from nowwam.keys import ACTION_CHUNK_KEY, IMAGE_KEY, STATE_KEY, WRIST_IMAGE_KEY
from nowwam.modules.model import NowWAM
from nowwam.policy_folder import FOLDER_FILES, EncoderSpec, NowWAMPolicy, read_document

SPEC = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3))
CONFIG = {"model": {"chunk_size": 4}, "data": {"normalizer": "minmax"}}
COMMIT = "0123456789abcdef0123456789abcdef01234567"


def _obs():
    g = torch.Generator().manual_seed(1)
    return TensorDict({IMAGE_KEY: torch.randint(0, 256, (2, 3, 40, 40), generator=g, dtype=torch.uint8),
                       WRIST_IMAGE_KEY: torch.randint(0, 256, (2, 3, 40, 40), generator=g, dtype=torch.uint8),
                       STATE_KEY: torch.rand(2, 8, generator=g),
                       "language_instruction": ["pick up the bowl", "open the drawer"]}, [2])


def _policy(spec=SPEC):
    torch.manual_seed(0)
    model = NowWAM.from_config(CONFIG["model"], text_dim=48)
    norm = BoundsNormalize({ACTION_CHUNK_KEY: (-torch.ones(7), 2 * torch.ones(7)), STATE_KEY: (torch.zeros(8), torch.ones(8))})
    return NowWAMPolicy.from_parts(model, CONFIG, spec, norm, gripper="pm1", card={"trained_on": {"dataset": "toy"}})


def _fake_hub_cache(cache, repo_id, folder, commit=COMMIT):
    """What ``snapshot_download`` leaves on disk: ``models--org--name/{refs/main, snapshots/<commit>/...}``."""
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    shutil.copytree(folder, repo / "snapshots" / commit)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    return repo


@pytest.fixture
def offline(monkeypatch):
    """No network: huggingface_hub answers from its cache only (the loading code itself is the real one)."""
    import huggingface_hub.constants as constants

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)


def test_save_then_from_pretrained_by_path_gives_the_same_actions_and_a_model_card(tmp_path):
    policy = _policy()
    want = policy(_obs())[ACTION_CHUNK_KEY]
    policy.save_pretrained(tmp_path / "p")
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == sorted(FOLDER_FILES)
    card = (tmp_path / "p" / "README.md").read_text()
    assert card.startswith("---\n") and "library_name: nowwam" in card and "**dataset**: toy" in card
    loaded = NowWAMPolicy.from_pretrained(tmp_path / "p")
    assert torch.equal(loaded(_obs())[ACTION_CHUNK_KEY], want)
    assert loaded.gripper == {"convention": "pm1", "index": -1} and loaded.card["trained_on"] == {"dataset": "toy"}


def test_a_hub_id_loads_through_snapshot_download_from_the_cache_offline(tmp_path, offline):
    policy = _policy()
    want = policy(_obs())[ACTION_CHUNK_KEY]
    policy.save_pretrained(tmp_path / "p")
    _fake_hub_cache(tmp_path / "cache", "nowwam-org/tiny-policy", tmp_path / "p")
    for revision in (None, COMMIT):
        loaded = NowWAMPolicy.from_pretrained("nowwam-org/tiny-policy", revision=revision, cache_dir=tmp_path / "cache")
        assert torch.equal(loaded(_obs())[ACTION_CHUNK_KEY], want)
    # the mixin's own entry point reaches the same loader
    from huggingface_hub import ModelHubMixin

    assert isinstance(loaded, ModelHubMixin)
    with pytest.raises(Exception, match="nowwam-org/other"):  # not in the cache, no network: the hub's own error
        NowWAMPolicy.from_pretrained("nowwam-org/other", cache_dir=tmp_path / "cache")


def test_a_frozen_part_named_by_hub_id_and_revision_loads_from_the_hub_cache(tmp_path, offline, monkeypatch):
    """An unchanged frozen part is stored as hub id + revision, never a local path; diffusers resolves it offline."""
    import huggingface_hub.constants as constants

    from nowwam.modules.encoders import Flux2LatentEncoder

    src = tmp_path / "vae_repo"
    Flux2LatentEncoder.tiny(seed=5).save_pretrained(src)  # src/vae, as in a pipeline repository
    _fake_hub_cache(tmp_path / "hub", "nowwam-org/tiny-vae", src)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    spec = EncoderSpec(**{**SPEC.__dict__, "vae": f"nowwam-org/tiny-vae@{COMMIT}"})
    policy = _policy(spec)
    want = policy(_obs())[ACTION_CHUNK_KEY]
    policy.save_pretrained(tmp_path / "p")
    doc = json.loads((tmp_path / "p" / "config.json").read_text())
    assert doc["encoders"]["vae"] == f"nowwam-org/tiny-vae@{COMMIT}"
    assert not (tmp_path / "p" / "vae").exists()  # a hub part is not copied
    assert torch.equal(NowWAMPolicy.from_pretrained(tmp_path / "p")(_obs())[ACTION_CHUNK_KEY], want)


def test_push_to_hub_uploads_the_folder_save_pretrained_writes(tmp_path, monkeypatch):
    """The network calls are mocked; what is uploaded is the real folder, and it loads."""
    from huggingface_hub import HfApi

    uploaded = {}

    class Repo:
        repo_id = "nowwam-org/pushed"

    def upload_folder(self, *, repo_id, folder_path, **kwargs):
        shutil.copytree(folder_path, tmp_path / "uploaded")
        uploaded["repo_id"] = repo_id
        return "https://huggingface.co/nowwam-org/pushed/commit/0"

    monkeypatch.setattr(HfApi, "create_repo", lambda self, **kwargs: Repo())
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    policy = _policy()
    policy.push_to_hub("nowwam-org/pushed")
    assert uploaded["repo_id"] == "nowwam-org/pushed"
    assert sorted(p.name for p in (tmp_path / "uploaded").iterdir()) == sorted(FOLDER_FILES)
    assert torch.equal(NowWAMPolicy.from_pretrained(tmp_path / "uploaded")(_obs())[ACTION_CHUNK_KEY],
                       policy(_obs())[ACTION_CHUNK_KEY])


def test_a_name_that_is_neither_a_folder_nor_a_hub_id_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such policy folder, and not a hub id"):
        NowWAMPolicy.from_pretrained(str(tmp_path / "missing" / "deep" / "policy"))


def test_a_run_folder_and_a_policy_folder_hold_one_document(tmp_path):
    """24.3: the run folder's policy.json and the policy folder's config.json are the same format."""
    from nowwam.training.bundle import load_policy_bundle, write_policy_bundle
    from tests.training.toy_run import make_trainer

    trainer = make_trainer(str(tmp_path / "run"), steps=1, ckpt_every=1)
    trainer.train()
    spec = EncoderSpec(text_hidden_layers=(1, 2, 3), tiny_text={"hidden_size": 16, "head_dim": 8, "max_length": 32})
    write_policy_bundle(tmp_path / "run", trainer.cfg, spec, gripper="unit")
    policy, info = load_policy_bundle(tmp_path / "run")
    assert isinstance(policy, NowWAMPolicy)
    policy.save_pretrained(tmp_path / "exported")
    run_doc = read_document(tmp_path / "run" / "policy.json")
    folder_doc = read_document(tmp_path / "exported" / "config.json")
    # the run folder stays on its machine; what is shared holds the run's name, not its path
    assert run_doc["config"]["train"]["out_dir"] == str(tmp_path / "run")
    assert folder_doc["config"]["train"]["out_dir"] == "run"
    run_doc["config"]["train"]["out_dir"] = "run"
    assert {k: run_doc[k] for k in ("format", "version", "config", "encoders", "gripper", "recipe")} == \
        {k: folder_doc[k] for k in ("format", "version", "config", "encoders", "gripper", "recipe")}
    obs = _obs()
    obs.set(IMAGE_KEY, torch.zeros(2, 3, 32, 32, dtype=torch.uint8))
    obs.set(WRIST_IMAGE_KEY, torch.zeros(2, 3, 32, 32, dtype=torch.uint8))
    a = policy(obs.clone())[ACTION_CHUNK_KEY]
    b = NowWAMPolicy.from_pretrained(tmp_path / "exported")(obs.clone())[ACTION_CHUNK_KEY]
    assert torch.equal(a, b)


def test_a_folder_of_the_first_format_version_still_loads(tmp_path, caplog):
    """Folders exported before the one format (version 1: no architecture, parts by local path) load, with a warning."""
    policy = _policy()
    policy.save_pretrained(tmp_path / "p")
    doc = json.loads((tmp_path / "p" / "config.json").read_text())
    doc.update(version=1)
    for key in ("backbone", "card"):
        doc.pop(key)
    (tmp_path / "p" / "config.json").write_text(json.dumps(doc))
    loaded = NowWAMPolicy.from_pretrained(tmp_path / "p")
    assert torch.equal(loaded(_obs())[ACTION_CHUNK_KEY], policy(_obs())[ACTION_CHUNK_KEY])
    assert "re-save it" in caplog.text


def test_the_model_card_gains_the_evaluation_table_after_saving(tmp_path):
    from nowwam.policy_folder import update_model_card

    _policy().save_pretrained(tmp_path / "p")
    weights = (tmp_path / "p" / "model.safetensors").read_bytes()
    readme = update_model_card(tmp_path / "p", eval_table="libero_object  9/10")
    assert "## Evaluation" in readme.read_text() and "libero_object  9/10" in readme.read_text()
    assert "**dataset**: toy" in readme.read_text()  # what was there stays
    assert NowWAMPolicy.from_pretrained(tmp_path / "p").card["eval_table"] == "libero_object  9/10"
    assert (tmp_path / "p" / "model.safetensors").read_bytes() == weights


def test_a_planted_symlink_in_a_frozen_parts_folder_is_refused(tmp_path):
    """A folder someone sent may not make the loader read files outside it through a link in ``vae/``."""
    from nowwam.modules.encoders import Flux2LatentEncoder

    src = tmp_path / "stack"
    Flux2LatentEncoder.tiny(seed=5).save_pretrained(src)
    policy = _policy(EncoderSpec(**{**SPEC.__dict__, "vae": str(src)}))
    policy.save_pretrained(tmp_path / "p")
    assert (tmp_path / "p" / "vae" / "config.json").is_file()
    weights = next((tmp_path / "p" / "vae").glob("*.safetensors"))
    weights.unlink()
    weights.symlink_to(next((src / "vae").glob("*.safetensors")))
    with pytest.raises(OSError, match="resolves outside"):
        NowWAMPolicy.from_pretrained(tmp_path / "p")


def test_a_relative_local_part_is_stored_in_the_folder_not_taken_for_a_hub_id(tmp_path, monkeypatch):
    from nowwam.modules.encoders import Flux2LatentEncoder

    monkeypatch.chdir(tmp_path)
    Flux2LatentEncoder.tiny(seed=5).save_pretrained(tmp_path / "local" / "stack")
    policy = _policy(EncoderSpec(**{**SPEC.__dict__, "vae": "local/stack"}))  # reads like "org/name"
    policy.save_pretrained(tmp_path / "p")
    assert json.loads((tmp_path / "p" / "config.json").read_text())["encoders"]["vae"] == "."
