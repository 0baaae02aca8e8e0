"""Checkpoints get the modes open() and mkdir() give under the umask, not mkstemp's 0600 / mkdtemp's 0700.

Issue "policies and runs as users keep and share them", item 4: a colleague sharing a cluster
run folder must be able to read (and resume from) its checkpoints.
"""
import os
import warnings

import pytest
import torch

from nowwam.training.checkpoint_io import atomic_save, read_checkpoint_file
from nowwam.training.checkpoint_sharded import check_sharded_checkpoint, save_sharded


def _modes(folder):
    return {p.name: os.stat(p).st_mode & 0o777 for p in [folder, *folder.rglob("*")]}


@pytest.mark.parametrize("mask", [0o022, 0o002])
def test_a_single_file_checkpoint_gets_the_mode_open_gives(tmp_path, umask, mask):
    umask(mask)
    path = atomic_save({"step": 1, "w": torch.zeros(2)}, tmp_path / "step_00000001.pt")
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~mask
    assert read_checkpoint_file(path)["step"] == 1


@pytest.mark.parametrize("mask", [0o022, 0o002])
def test_a_sharded_checkpoint_folder_and_its_files_get_the_modes_of_mkdir_and_open(tmp_path, umask, mask):
    umask(mask)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # DCP notes that it saves in a single process
        folder = save_sharded({"model": torch.nn.Linear(2, 1).state_dict()}, {"step": 3, "config": {}},
                              tmp_path / "checkpoints", 3)
    modes = _modes(folder)
    assert modes.pop(folder.name) == 0o777 & ~mask  # the folder: mkdir's mode, not a fixed 0755
    assert modes and set(modes.values()) == {0o666 & ~mask}, modes
    assert check_sharded_checkpoint(folder)["step"] == 3
