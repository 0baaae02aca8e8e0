"""A save is whole or absent: a process SIGKILLed mid-save leaves the old policy or the new one, never a mix."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from nowwam.data import BoundsNormalize
from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY
from nowwam.modules.model import NowWAM
from nowwam.policy_folder import NowWAMPolicy
from tests.policy_folder.test_policy_folder_hub import CONFIG, SPEC, _obs

ROOT = Path(__file__).resolve().parents[2]


def make_policy(which: int) -> NowWAMPolicy:
    """Policy 0 and policy 1 differ in their weights *and* their normaliser: a mix of the two acts like neither."""
    torch.manual_seed(which)
    model = NowWAM.from_config(CONFIG["model"], text_dim=48)
    norm = BoundsNormalize({ACTION_CHUNK_KEY: (-torch.ones(7) * (1 + which), 2 * torch.ones(7)),
                            STATE_KEY: (torch.zeros(8), torch.ones(8) * (1 + which))})
    return NowWAMPolicy.from_parts(model, CONFIG, SPEC, norm, gripper="pm1")


#: the child: saves policy 1 over the folder holding policy 0, and SIGKILLs itself at the n-th file write
_CHILD = """
import os, signal, sys
import nowwam.policy_folder.folder as folder
from tests.policy_folder.test_whole_save import make_policy

target, kill_at = sys.argv[1], int(sys.argv[2])
writes = []
real = folder.atomic_write

def atomic_write(path, *args, **kwargs):
    out = real(path, *args, **kwargs)
    writes.append(path)
    if len(writes) == kill_at:
        os.kill(os.getpid(), signal.SIGKILL)  # no cleanup, no finally: as a killed job
    return out

folder.atomic_write = atomic_write
make_policy(1).save_pretrained(target)
print("saved", len(writes))
"""


@pytest.fixture(scope="module")
def actions():
    return [make_policy(i)(_obs())[ACTION_CHUNK_KEY] for i in (0, 1)]


@pytest.mark.parametrize("kill_at", [1, 2, 3])
def test_a_save_killed_after_some_files_leaves_the_old_policy_or_the_new_one(tmp_path, actions, kill_at):
    make_policy(0).save_pretrained(tmp_path / "policy")
    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", _CHILD, str(tmp_path / "policy"), str(kill_at)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == -signal.SIGKILL, (done.returncode, done.stdout, done.stderr[-3000:])
    got = NowWAMPolicy.from_pretrained(tmp_path / "policy")(_obs())[ACTION_CHUNK_KEY]
    assert torch.equal(got, actions[0]) or torch.equal(got, actions[1]), "a policy that never existed loaded"
    assert torch.equal(got, actions[0])  # killed before the swap: the old one, untouched
    # the next save replaces it whole, and clears what the killed one left beside it
    make_policy(1).save_pretrained(tmp_path / "policy")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".policy.lock", "policy"]  # no staging folder left
    assert torch.equal(NowWAMPolicy.from_pretrained(tmp_path / "policy")(_obs())[ACTION_CHUNK_KEY], actions[1])


def test_saving_over_a_folder_keeps_the_files_it_does_not_own(tmp_path, actions):
    """A user's notes beside the policy stay; a frozen part the new policy no longer stores goes."""
    make_policy(0).save_pretrained(tmp_path / "policy")
    (tmp_path / "policy" / "NOTES.md").write_text("mine")
    (tmp_path / "policy" / "vae").mkdir()
    (tmp_path / "policy" / "vae" / "config.json").write_text("{}")  # as a previous policy with a stored VAE had
    make_policy(1).save_pretrained(tmp_path / "policy")
    assert (tmp_path / "policy" / "NOTES.md").read_text() == "mine"
    assert not (tmp_path / "policy" / "vae").exists()
    assert torch.equal(NowWAMPolicy.from_pretrained(tmp_path / "policy")(_obs())[ACTION_CHUNK_KEY], actions[1])


def test_saving_over_a_file_is_refused_by_name(tmp_path):
    (tmp_path / "policy").write_text("not a folder")
    with pytest.raises(NotADirectoryError, match="policy exists and is not a folder"):
        make_policy(0).save_pretrained(tmp_path / "policy")


def test_without_an_atomic_exchange_the_old_folder_is_renamed_aside_then_replaced(tmp_path, actions, monkeypatch):
    """Systems without ``renameat2`` (not Linux, some network file systems): two renames, same result."""
    import nowwam.policy_folder.swap as swap

    monkeypatch.setattr(swap, "_exchange", lambda a, b: False)
    make_policy(0).save_pretrained(tmp_path / "policy")
    (tmp_path / "policy" / "NOTES.md").write_text("mine")
    make_policy(1).save_pretrained(tmp_path / "policy")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".policy.lock", "policy"]  # no staging folder left
    assert (tmp_path / "policy" / "NOTES.md").read_text() == "mine"
    assert torch.equal(NowWAMPolicy.from_pretrained(tmp_path / "policy")(_obs())[ACTION_CHUNK_KEY], actions[1])
