"""Policy folders as users keep and share them: in the hub's real cache layout, by relative path, free of machine paths."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from nowwam.keys import ACTION_CHUNK_KEY
from nowwam.policy_folder import EncoderSpec, NowWAMPolicy
from nowwam.safe_write import UnsafePathError
from tests.hub_cache_helpers import as_hub_cache
from tests.policy_folder.test_policy_folder_hub import COMMIT, SPEC, _obs, _policy

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def offline(monkeypatch):
    import huggingface_hub.constants as constants

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A policy whose VAE came from a local folder (so ``vae/`` is stored in the policy folder), and its actions."""
    from nowwam.modules.encoders import Flux2LatentEncoder

    tmp = tmp_path_factory.mktemp("saved")
    Flux2LatentEncoder.tiny(seed=5).save_pretrained(tmp / "stack")
    policy = _policy(EncoderSpec(**{**SPEC.__dict__, "vae": str(tmp / "stack")}))
    policy.save_pretrained(tmp / "p")
    return tmp, policy(_obs())[ACTION_CHUNK_KEY]


def _actions(policy):
    return policy(_obs())[ACTION_CHUNK_KEY]


def test_a_policy_in_the_hub_cache_layout_loads_every_way(saved, tmp_path, offline):
    """Every file of the snapshot, the stored VAE's included, is a relative link into ../../blobs/."""
    tmp, want = saved
    snapshot = as_hub_cache(tmp / "p", tmp_path / "cache", "nowwam-org/tiny-policy", revision=COMMIT)
    (tmp_path / "cache" / "models--nowwam-org--tiny-policy" / "refs" / "v1").write_text(COMMIT)  # a tag
    assert os.readlink(snapshot / "vae" / "config.json").startswith("../../../blobs/")
    for how in ({}, {"revision": COMMIT}, {"revision": "main"}, {"revision": "v1"}, {"local_files_only": True}):
        loaded = NowWAMPolicy.from_pretrained("nowwam-org/tiny-policy", cache_dir=tmp_path / "cache", **how)
        assert torch.equal(_actions(loaded), want), how
    assert torch.equal(_actions(NowWAMPolicy.from_pretrained(snapshot)), want)  # the snapshot folder as a path


def test_the_eval_harness_loads_a_hub_id_from_the_real_cache_layout(saved, tmp_path, offline, monkeypatch):
    """``python -m nowwam.eval --policy org/name`` goes through policy_folder_factory: the same snapshot loads."""
    import huggingface_hub.constants as constants

    from nowwam.eval.policies import policy_folder_factory

    tmp, want = saved
    as_hub_cache(tmp / "p", tmp_path / "cache", "nowwam-org/tiny-policy", revision=COMMIT)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "cache"))
    factory, folder, doc = policy_folder_factory("nowwam-org/tiny-policy")
    assert torch.equal(_actions(factory()), want) and doc["encoders"].vae == "."


def test_a_link_may_resolve_inside_the_cache_root_never_outside_it(saved, tmp_path, offline):
    tmp, _ = saved
    snapshot = as_hub_cache(tmp / "p", tmp_path / "cache", "nowwam-org/tiny-policy", revision=COMMIT)
    elsewhere = tmp_path / "cache" / "elsewhere.json"  # inside the cache root, outside the repository: allowed
    elsewhere.write_text((snapshot / "normalizer.json").read_text())
    (snapshot / "normalizer.json").unlink()
    (snapshot / "normalizer.json").symlink_to(os.path.relpath(elsewhere, snapshot))
    NowWAMPolicy.from_pretrained("nowwam-org/tiny-policy", cache_dir=tmp_path / "cache")
    outside = tmp_path / "outside.json"  # beside the cache root: refused, relative or absolute
    outside.write_text(elsewhere.read_text())
    for target in (os.path.relpath(outside, snapshot), outside):
        (snapshot / "normalizer.json").unlink()
        (snapshot / "normalizer.json").symlink_to(target)
        with pytest.raises(UnsafePathError, match="normalizer.json resolves outside the hub cache root"):
            NowWAMPolicy.from_pretrained("nowwam-org/tiny-policy", cache_dir=tmp_path / "cache")


def test_a_link_out_of_a_plain_policy_folder_is_refused_for_every_file(saved, tmp_path):
    """The same rule outside the cache: the folder itself is the bound, for config.json and the weights too."""
    import shutil

    tmp, _ = saved
    shutil.copytree(tmp / "p", tmp_path / "p")
    (tmp_path / "p" / "model.safetensors").unlink()
    (tmp_path / "p" / "model.safetensors").symlink_to(tmp / "p" / "model.safetensors")
    with pytest.raises(UnsafePathError, match="model.safetensors resolves outside"):
        NowWAMPolicy.from_pretrained(tmp_path / "p")


_LOAD_FROM_CWD = """
import sys, torch
from pathlib import Path
from nowwam.policy_folder import NowWAMPolicy
from tests.policy_folder.test_policy_folder_hub import _obs
want = torch.load(sys.argv[2], weights_only=True)
for name in (sys.argv[1], Path(sys.argv[1])):
    got = NowWAMPolicy.from_pretrained(name)(_obs())["vla_action", "chunk"]
    assert torch.equal(got, want), name
print("ok")
"""


def test_a_relative_folder_loads_from_another_working_directory(saved, tmp_path):
    """``from_pretrained("run/policy")`` (str or Path), with the working directory elsewhere than the repository."""
    import shutil

    tmp, want = saved
    shutil.copytree(tmp / "p", tmp_path / "work" / "run" / "policy")
    torch.save(want, tmp_path / "want.pt")
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", _LOAD_FROM_CWD, "run/policy", str(tmp_path / "want.pt")],
                          cwd=tmp_path / "work", env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "ok" in done.stdout, done.stderr[-3000:]


def test_what_is_shared_holds_no_path_of_the_saving_machine(saved, tmp_path):
    """Not ``train.out_dir``, not the VAE's ``_name_or_path``: no file of the folder names the saving machine's disk."""
    from nowwam.modules.model import NowWAM
    from nowwam.training.config import EvalConfig, ExperimentConfig, ModelConfig, TrainConfig
    from nowwam.training.export import export_policy

    tmp, _ = saved
    cfg = ExperimentConfig(model=ModelConfig(chunk_size=4), eval=EvalConfig(chunk_execute=4),
                           train=TrainConfig(out_dir=str(tmp_path / "runs" / "mine")))
    spec = EncoderSpec(**{**SPEC.__dict__, "vae": str(tmp / "stack")})
    out = export_policy(tmp_path / "exported", NowWAM.from_config({"chunk_size": 4}, text_dim=48), cfg, spec)
    files = sorted(p for p in out.rglob("*") if p.is_file())
    assert (out / "vae" / "config.json") in files
    for path in files:
        data = path.read_bytes()
        for machine in {str(tmp_path), str(tmp), str(Path.home())} - {"/"}:
            assert machine.encode() not in data, f"{path.relative_to(out)} names {machine}"
    doc = json.loads((out / "config.json").read_text())
    assert doc["config"]["train"]["out_dir"] == "mine"
    assert "_name_or_path" not in json.loads((out / "vae" / "config.json").read_text())
    NowWAMPolicy.from_pretrained(out)  # and it still loads
