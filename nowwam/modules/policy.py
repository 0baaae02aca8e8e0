"""NowWAM as a TorchRL policy: one clean backbone pass, then an action chunk.

:class:`NowWAMActor` reads a latent, cached text features and the proprio
state and writes an action chunk at ``("vla_action", "chunk")`` (and its first
step at ``"action"``). Encoders that turn camera images / instructions into
those inputs are separate TensorDict modules; :func:`make_nowwam_policy` chains
them, and the result composes with
:class:`~torchrl.modules.MultiStepActorWrapper` for chunk execution.
"""
from __future__ import annotations

from typing import Protocol

import torch
from tensordict import TensorDictBase
from torch import nn
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey

from nowwam.keys import (
    ACTION_CHUNK_KEY,
    ACTION_KEY,
    LATENT_KEY,
    STATE_DIM_MASK_KEY,
    STATE_KEY,
    TEXT_EMBEDS_KEY,
    TEXT_MASK_KEY,
)
from nowwam.modules.checks import value_checks_enabled
from nowwam.modules.model import NowWAM
from nowwam.modules.state_mask import mask_state
from nowwam.modules.precision import cast_model, check_precision, run_precision

__all__ = ["NowWAMActor", "make_nowwam_policy", "set_noise_seed"]


class _Normalizer(Protocol):
    """Keyed statistics, e.g. :class:`nowwam.data.BoundsNormalize`."""

    def normalize(self, key: NestedKey, x: torch.Tensor) -> torch.Tensor: ...

    def unnormalize(self, key: NestedKey, x: torch.Tensor) -> torch.Tensor: ...


class NowWAMActor(TensorDictModuleBase):
    """TensorDict actor around :meth:`NowWAM.act`.

    Inputs are read at ``latent_key``, ``text_embeds_key``, ``text_mask_key`` and
    ``state_key`` and may carry any batch shape (``[]`` for a single env). The
    chunk ``[*B, T, A]`` is written at ``chunk_key`` and, unless ``action_key`` is
    None, its first step ``[*B, A]`` at ``action_key``.

    Args:
        model: a trained :class:`~nowwam.modules.NowWAM`.
        normalizer: optional keyed normaliser with the training statistics
            (``normalize(key, x)`` / ``unnormalize(key, x)``, e.g.
            :class:`nowwam.data.BoundsNormalize` restored from the checkpoint):
            the state is normalised under ``state_key`` before the model and the
            chunk un-normalised under ``chunk_key`` after it.
        generator: optional ``torch.Generator`` for the head's noise.
        noise_seed: ``None`` (default): the head's input noise is drawn afresh at every call, so
            the same observation gives a different chunk call to call (the LIBERO regression head
            maps pure noise to the chunk; a policy folder's actor draws from one seeded
            generator, so a *sequence* of calls repeats, a single call does not). An int: the
            deterministic mode, the noise is re-drawn from this seed at every call, so the same
            observation (at the same place in the same batch shape) gives the same chunk every
            time, whatever ran before. Settable later (``actor.noise_seed = 0``, or
            :func:`set_noise_seed` on a whole policy such as ``NowWAMPolicy``).
        no_grad: run under ``torch.no_grad`` (default True).
        precision: ``"fp32"`` (default), ``"bf16"`` (weights and inputs in
            bf16) or ``"bf16_fp32_residual"`` (bf16 weights, fp32 residual
            streams and softmax, bf16 matmuls under autocast: the authors'
            scored inference path, see :mod:`nowwam.modules.precision`). The
            bf16 modes cast ``model``'s weights in place; the chunk is returned
            in fp32 either way.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = NowWAMActor(NowWAM.tiny())
        >>> td = TensorDict({"observation": {
        ...     "latent": torch.randn(128, 2, 4), "state": torch.randn(8),
        ...     "text_embeds": torch.randn(5, 48), "text_mask": torch.ones(5, dtype=torch.bool)}}, [])
        >>> actor(td)["vla_action", "chunk"].shape, td["action"].shape
        (torch.Size([16, 7]), torch.Size([7]))
        >>> actor.noise_seed = 0  # deterministic: one observation, one chunk
        >>> torch.equal(actor(td.clone())["action"], actor(td.clone())["action"])
        True
    """

    def __init__(
        self,
        model: NowWAM,
        *,
        latent_key: NestedKey = LATENT_KEY,
        text_embeds_key: NestedKey = TEXT_EMBEDS_KEY,
        text_mask_key: NestedKey = TEXT_MASK_KEY,
        state_key: NestedKey | None = STATE_KEY,
        chunk_key: NestedKey = ACTION_CHUNK_KEY,
        action_key: NestedKey | None = ACTION_KEY,
        normalizer: _Normalizer | None = None,
        generator: torch.Generator | None = None,
        noise_seed: int | None = None,
        no_grad: bool = True,
        precision: str = "fp32",
    ) -> None:
        super().__init__()
        self.precision = check_precision(precision, "NowWAMActor: precision")
        self.model = cast_model(model, precision)
        self.latent_key, self.text_embeds_key, self.text_mask_key = latent_key, text_embeds_key, text_mask_key
        self.state_key, self.chunk_key, self.action_key = state_key, chunk_key, action_key
        self.in_keys = [latent_key, text_embeds_key, text_mask_key] + ([state_key] if state_key is not None else [])
        self.out_keys = [chunk_key] + ([action_key] if action_key is not None else [])
        self.normalizer = normalizer
        self.generator = generator
        self._compiled = False
        self.noise_seed = noise_seed  # checked by its setter
        self.no_grad = no_grad
        self._act = model.act

    @property
    def noise_seed(self) -> int | None:
        """The deterministic mode's seed (``None``: the head's noise is drawn afresh at each call)."""
        return self._noise_seed

    @noise_seed.setter
    def noise_seed(self, seed: int | None) -> None:
        if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool)):
            raise TypeError(f"NowWAMActor: noise_seed must be an int or None, got {seed!r}")
        if seed is not None and self._compiled:
            raise ValueError("NowWAMActor: noise_seed cannot be used on a compiled actor (torch.compile cannot trace "
                             "a torch.Generator)")
        self._noise_seed = seed

    def compile(self, **compile_kwargs) -> "NowWAMActor":
        """Compile the model's :meth:`~NowWAM.act` (default ``fullgraph=True``); returns ``self``.

        The data-dependent input checks (finite values, a valid first text
        token) then run here, once per call and outside the graph, where the
        chunk has to come back to the host anyway; inside the graph they are
        skipped (see :mod:`nowwam.modules.checks`). A ``generator`` cannot be
        traced: compile an actor built without one.

        Examples:
            >>> import torch
            >>> actor = NowWAMActor(NowWAM.tiny()).compile()  # compiles lazily, on the first call
            >>> actor._compiled
            True
        """
        if self.generator is not None or self.noise_seed is not None:
            raise ValueError("NowWAMActor.compile: torch.compile cannot trace a torch.Generator; build the actor "
                             "without generator= / noise_seed= (seed with torch.manual_seed) to compile it.")
        compile_kwargs.setdefault("fullgraph", True)
        self._act = torch.compile(self.model.act, **compile_kwargs)
        self._compiled = True
        return self

    def _call_generator(self) -> torch.Generator | None:
        """This call's noise generator: ``generator`` as it stands, or one re-seeded with ``noise_seed``."""
        if self.noise_seed is None:
            return self.generator
        generator = self.generator if self.generator is not None else torch.Generator()
        return generator.manual_seed(self.noise_seed)

    def _read(self, td: TensorDictBase, key: NestedKey, batch: torch.Size | None, trailing: int) -> torch.Tensor:
        """The input at ``key``, its leading (batch) dims flattened to one."""
        value = td.get(key, None)
        if value is None:
            raise KeyError(
                f"NowWAMActor: missing input {key!r}; got keys {sorted(map(str, td.keys(True, True)))}. "
                "Chain an encoder module (see make_nowwam_policy) or precompute it."
            )
        if value.ndim < trailing:
            raise ValueError(f"NowWAMActor: {key!r} needs at least {trailing} dims, got shape {tuple(value.shape)}.")
        lead = value.shape[: value.ndim - trailing]
        if batch is not None and lead != batch:
            raise ValueError(
                f"NowWAMActor: {key!r} of shape {tuple(value.shape)} does not share the batch shape "
                f"{tuple(batch)} of the latent."
            )
        return value.reshape(-1, *value.shape[value.ndim - trailing :])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad() if self.no_grad else torch.enable_grad():
            return self._forward(tensordict)

    def _forward(self, td: TensorDictBase) -> TensorDictBase:
        latent = self._read(td, self.latent_key, None, 3).float()
        batch = td.get(self.latent_key).shape[:-3]  # the latent defines the batch shape
        text = self._read(td, self.text_embeds_key, batch, 2).float()
        mask = self._read(td, self.text_mask_key, batch, 1).bool()
        state = None
        if self.state_key is not None:
            state = self._read(td, self.state_key, batch, 1).float()
            if self.normalizer is not None:
                state = self.normalizer.normalize(self.state_key, state)
            dims = td.get(STATE_DIM_MASK_KEY, None)  # a mixed-embodiment policy: padded dims read as 0
            if dims is not None:
                state = mask_state(state, dims.reshape(-1, dims.shape[-1]) if dims.ndim > 1 else dims)
        if self.precision == "bf16":  # the authors cast the MoT's and the proprio projection's inputs
            latent, text = latent.bfloat16(), text.bfloat16()
            state = None if state is None else state.bfloat16()
        with run_precision(self.model, self.precision, latent.device.type):
            if self._compiled:  # (noise_seed refuses to be set on a compiled actor)
                if value_checks_enabled():  # once per call, outside the compiled graph
                    self.model.backbone.check_values(latent, text, mask, state=state)
                chunk = self._act(latent, text, mask, state)
            else:
                chunk = self._act(latent, text, mask, state, generator=self._call_generator())
        chunk = chunk.float()
        if self.normalizer is not None:
            chunk = self.normalizer.unnormalize(self.chunk_key, chunk)
        chunk = chunk.reshape(*batch, *chunk.shape[1:])
        td.set(self.chunk_key, chunk)
        if self.action_key is not None:
            td.set(self.action_key, chunk[..., 0, :])
        return td


def set_noise_seed(policy: nn.Module, seed: int | None) -> int:
    """Set ``noise_seed`` on every :class:`NowWAMActor` inside ``policy`` (e.g. a ``NowWAMPolicy``); returns how many.

    ``seed`` an int: the deterministic mode (same observation, same chunk, every call); ``None``:
    fresh noise per call again. See :class:`NowWAMActor`.

    Examples:
        >>> policy = make_nowwam_policy(NowWAMActor(NowWAM.tiny()))
        >>> set_noise_seed(policy, 0), policy[-1].noise_seed
        (1, 0)
    """
    actors = [m for m in policy.modules() if isinstance(m, NowWAMActor)]
    if not actors:
        raise ValueError(f"set_noise_seed: no NowWAMActor inside the {type(policy).__name__} given")
    for actor in actors:
        actor.noise_seed = seed
    return len(actors)


def make_nowwam_policy(actor: NowWAMActor, *encoders: TensorDictModuleBase) -> TensorDictSequential:
    """Chain encoder modules (images -> latent, instruction -> text features) before the actor.

    Examples:
        >>> policy = make_nowwam_policy(NowWAMActor(NowWAM.tiny()))
        >>> policy.out_keys[-2:]
        [('vla_action', 'chunk'), 'action']
    """
    return TensorDictSequential(*encoders, actor)
