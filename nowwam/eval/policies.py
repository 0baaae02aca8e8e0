"""Trivial chunk policies for smoke tests and harness checks, the gripper post-processing of any policy, and the
picklable loader of a policy folder (``python -m nowwam.eval --policy <folder>``)."""
from __future__ import annotations

import functools
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

# re-exported: the wrapper moved down to data/gripper.py so training need not import eval
from nowwam.data.gripper import with_gripper_convention
from nowwam.keys import ACTION_CHUNK_KEY, STATE_KEY

__all__ = ["ConstantChunkPolicy", "HoldStatePolicy", "RandomChunkPolicy", "with_gripper_convention",
           "load_policy_folder", "policy_folder_factory"]


class ConstantChunkPolicy(TensorDictModuleBase):
    """Emits the same action for every step of a ``[*B, chunk, dim]`` chunk.

    Default: zero motion, gripper open (-1) -- the LIBERO no-op.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"state": torch.zeros(1, 8)}}, [1])
        >>> ConstantChunkPolicy(chunk_size=4)(td)["vla_action", "chunk"].shape
        torch.Size([1, 4, 7])
    """

    def __init__(self, action: torch.Tensor | None = None, *, chunk_size: int = 16, action_dim: int = 7):
        super().__init__()
        if action is None:
            action = torch.zeros(action_dim)
            action[-1] = -1.0
        self.register_buffer("action", torch.as_tensor(action, dtype=torch.float32))
        self.chunk_size = int(chunk_size)
        self.in_keys = [STATE_KEY]
        self.out_keys = [ACTION_CHUNK_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lead = tensordict.get(STATE_KEY).shape[:-1]
        chunk = self.action.expand(*lead, self.chunk_size, self.action.shape[-1]).clone()
        tensordict.set(ACTION_CHUNK_KEY, chunk)
        return tensordict


class RandomChunkPolicy(ConstantChunkPolicy):
    """Uniform random actions in ``[-scale, scale]`` (seeded by ``torch.manual_seed``).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"state": torch.zeros(2, 8)}}, [2])
        >>> RandomChunkPolicy(chunk_size=3)(td)["vla_action", "chunk"].abs().max() <= 1
        tensor(True)
    """

    def __init__(self, *, scale: float = 1.0, chunk_size: int = 16, action_dim: int = 7):
        super().__init__(torch.zeros(action_dim), chunk_size=chunk_size, action_dim=action_dim)
        self.scale = float(scale)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        lead = tensordict.get(STATE_KEY).shape[:-1]
        chunk = (torch.rand(*lead, self.chunk_size, self.action.shape[-1]) * 2 - 1) * self.scale
        tensordict.set(ACTION_CHUNK_KEY, chunk)
        return tensordict


class HoldStatePolicy(TensorDictModuleBase):
    """Repeats the current state as every action of the chunk: holds the pose of absolute-joint robots.

    The no-op of RoboCasa GR1, whose 29-dim action is the joint targets in the
    layout of its 29-dim state.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"state": torch.arange(3.0).expand(1, 3)}}, [1])
        >>> HoldStatePolicy(chunk_size=2)(td)["vla_action", "chunk"].tolist()
        [[[0.0, 1.0, 2.0], [0.0, 1.0, 2.0]]]
    """

    def __init__(self, *, chunk_size: int = 16):
        super().__init__()
        self.chunk_size = int(chunk_size)
        self.in_keys = [STATE_KEY]
        self.out_keys = [ACTION_CHUNK_KEY]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = tensordict.get(STATE_KEY)
        tensordict.set(ACTION_CHUNK_KEY, state.unsqueeze(-2).expand(*state.shape[:-1], self.chunk_size, state.shape[-1]).clone())
        return tensordict


def load_policy_folder(folder: str | os.PathLike, *, expect: Mapping[str, Any] | None = None, seed: int = 0,
                       precision: str = "fp32"):
    """:meth:`NowWAMPolicy.from_pretrained <nowwam.policy_folder.NowWAMPolicy.from_pretrained>` of a local folder.

    Module-level so that ``functools.partial(load_policy_folder, folder, ...)``
    pickles to spawned evaluation workers, each of which loads its own copy.
    """
    from nowwam.policy_folder import NowWAMPolicy

    return NowWAMPolicy.from_pretrained(Path(folder), expect=expect, seed=seed, precision=precision)


def policy_folder_factory(source: str | os.PathLike, *, revision: str | None = None,
                          expect: Mapping[str, Any] | None = None, seed: int = 0, precision: str = "fp32"):
    """``(factory, folder, document)`` for a policy folder or a hub id holding one, before any weight is read.

    A hub id (``org/name``, ``org/name@rev``) is downloaded here, once
    (``snapshot_download``), so every worker loads the same snapshot from
    local disk; ``factory`` is a picklable zero-argument callable building the
    :class:`~nowwam.policy_folder.NowWAMPolicy` (the folder's recipe checked
    against ``expect``, its gripper convention applied). ``document`` is the
    folder's checked ``config.json`` (:func:`~nowwam.policy_folder.read_document`).

    Examples:
        >>> import tempfile
        >>> from nowwam.modules import NowWAM
        >>> from nowwam.policy_folder import EncoderSpec, NowWAMPolicy
        >>> spec = EncoderSpec(image_size=32, tiny_text={"hidden_size": 16, "head_dim": 8}, text_hidden_layers=(1, 2, 3))
        >>> model = NowWAM.from_config({"chunk_size": 4}, text_dim=48)
        >>> folder = Path(tempfile.mkdtemp()) / "policy"
        >>> NowWAMPolicy.from_parts(model, {"model": {"chunk_size": 4}}, spec).save_pretrained(folder)
        >>> factory, where, doc = policy_folder_factory(folder)
        >>> type(factory()).__name__, doc["recipe"]["model.chunk_size"]
        ('NowWAMPolicy', 4)
    """
    from nowwam.hub_cache import check_links
    from nowwam.policy_folder import read_document
    from nowwam.policy_folder.spec import is_hub_id, split_revision

    folder = Path(source)
    if not folder.is_dir():
        name = str(source)
        if not is_hub_id(name) or "/" not in name:
            raise FileNotFoundError(f"{name}: no such policy folder, and not a hub id ('org/name[@revision]')")
        repo, rev = split_revision(name)
        from huggingface_hub import snapshot_download

        try:
            folder = Path(snapshot_download(repo_id=repo, revision=revision or rev))
        except Exception as err:  # the hub's errors (offline, not found, gated) do not always name the repository
            raise FileNotFoundError(f"policy {name!r}: not a local folder, and the hub could not provide it: "
                                    f"{type(err).__name__}: {err}") from err
    path = folder / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: is {folder} a policy folder (NowWAMPolicy.save_pretrained)?")
    check_links(folder, "policy file")  # the one link rule, before config.json is read (as from_pretrained does)
    document = read_document(path)
    factory = functools.partial(load_policy_folder, folder.resolve(), expect=dict(expect or {}), seed=seed,
                                precision=precision)
    return factory, folder, document
