"""FSDP2 for NowWAM: ``fully_shard`` on the backbone's and the expert's blocks, a sharded EMA, a gathered eval copy.

:func:`shard_nowwam` applies :func:`torch.distributed.fsdp.fully_shard` to
every transformer block of the backbone (FLUX.2 double and single blocks,
Z-Image refiners and main layers), to every block of the action expert, and
last to the whole model (the root: embedders, state projection, action
input/output and the norms).

Why the two-pass attention survives sharding: the expert reads, at layer
``i``, the keys/values the backbone's block ``i`` computed (recorded by the
attention processors, see :mod:`nowwam.modules.backbones.recording`). Those
are *activations* of block ``i``, not parameters, so they outlive the
reshard after its forward. In backward, their gradient reaches block ``i``
through the same autograd nodes that its own attention output reaches, so
FSDP's pre-backward hook (on the block's outputs) has gathered the block's
weights before any of its backward ops run -- as long as the block's output
is differentiated. That is not the case for the *last* backbone block when
the visual loss is off (``loss.visual_loss=false``): its output is unused and
it feeds the loss only through its recorded K/V, so its backward would run on
freed weights (a crash, measured: SIGSEGV on CPU). :func:`shard_nowwam`
therefore keeps that one block gathered from forward to backward
(``reshard_after_forward=False``) when ``visual_loss=False``; every other
backbone block's output feeds the next block, whose K/V the expert reads, so
its pre-backward hook fires. ``tests/training/test_fsdp.py`` checks the
gradients against an unsharded model in both settings.

:class:`ShardedEMA` keeps the exponential moving average of the *local
shards* (each rank averages the part it owns; the average is elementwise, so
this equals the EMA of the full tensors), and is saved with the sharded
checkpoint. :func:`gather_full_state` assembles full tensors (a collective:
every rank calls it) for evaluation and export.
"""
from __future__ import annotations

from typing import Iterable

import torch
from torch import nn
from torch.distributed.fsdp import FSDPModule, fully_shard
from torch.distributed.tensor import DTensor

__all__ = ["shard_nowwam", "sharded_blocks", "ShardedEMA", "gather_full_state", "local"]

# attribute names of the block lists inside the backbones' diffusers transformers
_BACKBONE_BLOCK_LISTS = ("transformer_blocks", "single_transformer_blocks", "noise_refiner", "context_refiner",
                         "layers")


def sharded_blocks(model: nn.Module) -> tuple[list[nn.Module], list[nn.Module]]:
    """The backbone's and the expert's transformer blocks, in forward order.

    Raises:
        ValueError: the model has no ``backbone.transformer`` block lists or no
            ``expert.blocks`` (not a NowWAM-like model).

    Examples:
        >>> from nowwam.modules.model import NowWAM
        >>> bb, ex = sharded_blocks(NowWAM.tiny())
        >>> len(bb), len(ex)
        (4, 4)
    """
    inner = getattr(getattr(model, "backbone", None), "transformer", None)
    backbone = []
    for name in _BACKBONE_BLOCK_LISTS:
        blocks = getattr(inner, name, None) if inner is not None else None
        if isinstance(blocks, nn.ModuleList):
            backbone.extend(blocks)
    expert = list(getattr(getattr(model, "expert", None), "blocks", None) or [])
    if not backbone or not expert:
        raise ValueError(
            f"shard_nowwam: expected a NowWAM model with backbone.transformer block lists "
            f"{_BACKBONE_BLOCK_LISTS} and expert.blocks; found {len(backbone)} backbone and {len(expert)} expert "
            f"blocks in a {type(model).__name__}."
        )
    return backbone, expert


def shard_nowwam(model: nn.Module, *, mesh=None, visual_loss: bool = True,
                 reshard_after_forward: bool = True) -> nn.Module:
    """Apply FSDP2 in place: each backbone block, each expert block, then the root.

    Args:
        model: a :class:`~nowwam.modules.NowWAM` on its training device.
        mesh: a 1-D :class:`~torch.distributed.device_mesh.DeviceMesh` (default:
            all ranks of the default process group).
        visual_loss: whether the backbone's output (the velocity) is in the
            loss; False keeps the last backbone block gathered through
            backward (see the module docstring).
        reshard_after_forward: free each block's gathered weights after its
            forward (True = ZeRO-3, the memory-saving default; False = ZeRO-2).

    Returns:
        ``model`` (now an :class:`~torch.distributed.fsdp.FSDPModule`).
    """
    if isinstance(model, FSDPModule):
        raise ValueError("shard_nowwam: the model is already sharded.")
    backbone, expert = sharded_blocks(model)
    for i, block in enumerate(backbone):
        output_used = visual_loss or i < len(backbone) - 1
        fully_shard(block, mesh=mesh, reshard_after_forward=reshard_after_forward and output_used)
    for block in expert:
        fully_shard(block, mesh=mesh, reshard_after_forward=reshard_after_forward)
    # the root keeps its small leftover parameters gathered through backward (FSDP2 default for the root)
    fully_shard(model, mesh=mesh, reshard_after_forward=reshard_after_forward)
    return model


def local(t: torch.Tensor) -> torch.Tensor:
    """The rank's own shard of a DTensor (the tensor itself otherwise)."""
    return t.to_local() if isinstance(t, DTensor) else t


class ShardedEMA:
    """EMA of a (sharded or plain) module's parameters and floating buffers, updated shard by shard.

    Matches :class:`torch.optim.swa_utils.AveragedModel` with
    ``get_ema_multi_avg_fn(decay)`` and ``use_buffers=True``: the first update
    copies the weights, later ones compute ``ema = decay * ema + (1 - decay) * w``.

    Examples:
        >>> lin = nn.Linear(2, 2)
        >>> ema = ShardedEMA(lin, decay=0.5)
        >>> ema.update(lin); _ = lin.weight.data.add_(2.0); ema.update(lin)
        >>> torch.allclose(ema.state["weight"], lin.weight.detach() - 1.0)
        True
    """

    def __init__(self, module: nn.Module, decay: float) -> None:
        self.decay = float(decay)
        self.state: dict[str, torch.Tensor] = {n: t.detach().clone() for n, t in self._tensors(module)}
        self.n_averaged = 0

    @staticmethod
    def _tensors(module: nn.Module) -> Iterable[tuple[str, torch.Tensor]]:
        yield from module.named_parameters()
        yield from ((n, b) for n, b in module.named_buffers() if torch.is_floating_point(b))

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        live = dict(self._tensors(module))
        if set(live) != set(self.state):
            raise KeyError(f"ShardedEMA: the module's tensors changed: {sorted(set(live) ^ set(self.state))[:5]}")
        ema = [local(self.state[n]) for n in self.state]
        new = [local(live[n].detach()) for n in self.state]
        if self.n_averaged == 0:
            torch._foreach_copy_(ema, new)
        else:
            torch._foreach_lerp_(ema, new, 1.0 - self.decay)
        self.n_averaged += 1

    update_parameters = update  # the name AveragedModel uses, so the trainer calls either the same way

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Names -> (sharded) tensors, plus ``n_averaged`` as a 0-d tensor (DCP saves tensors only)."""
        return {**self.state, "n_averaged": torch.tensor(self.n_averaged)}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        missing = sorted(set(self.state) - set(state))
        if missing:
            raise KeyError(f"ShardedEMA: the checkpoint's EMA lacks {missing[:5]}")
        with torch.no_grad():
            for n, t in self.state.items():
                local(t).copy_(local(state[n]))
        self.n_averaged = int(state["n_averaged"])


def gather_full_state(tensors: dict[str, torch.Tensor], to_cpu: bool = True) -> dict[str, torch.Tensor]:
    """Full (unsharded) copies of every tensor; a collective: call it on every rank, in the same order."""
    out = {}
    for n, t in tensors.items():
        full = t.full_tensor() if isinstance(t, DTensor) else t.detach()
        out[n] = full.cpu() if to_cpu else full
    return out
