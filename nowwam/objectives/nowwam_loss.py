"""NowWAM's training objective and the paper's baselines/ablations as options."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from nowwam.keys import (
    ACTION_CHUNK_KEY,
    ACTION_DIM_MASK_KEY,
    ACTION_IS_PAD_KEY,
    LATENT_KEY,
    NOISER_NAMESPACE,
    STATE_DIM_MASK_KEY,
    STATE_KEY,
    TARGET_LATENT_KEY,
    TEXT_EMBEDS_KEY,
    TEXT_MASK_KEY,
)
from nowwam.modules.model import NowWAM
from nowwam.modules.checks import check_finite
from nowwam.modules.noiser import FlowNoiser
from nowwam.modules.state_mask import mask_state
from nowwam.objectives.functional import masked_action_mse, per_sample_mse
from nowwam.value_checks import value_checks, value_checks_enabled

__all__ = ["NowWAMLoss", "VisualTarget", "SigmaSampling"]

VisualTarget = Literal["current", "future", "past", "separate_current"]
SigmaSampling = Literal["shifted", "uniform", "clean"]
_TARGETS = ("current", "future", "past", "separate_current")
_SIGMAS = ("shifted", "uniform", "clean")


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


class NowWAMLoss(LossModule):
    """Joint denoising + action loss ``lambda_vis * L_denoise + lambda_act * L_action``.

    The default is NowWAM: the *current* latent is noised along the flow
    (shifted sigma, ``s = 0.25``), the backbone predicts ``noise - latent`` and the
    action expert reads the same (noisy) stream. The other options reproduce
    the paper's controlled comparisons:

    * ``visual_target="future" | "past"`` (with ``target_offset=k``): an
      ImageWAM-style second stream, the latent ``k`` steps ahead/behind (read
      from ``target_latent``), is noised and denoised while the clean current
      stream conditions it; actions do not attend to the target.
    * ``visual_target="separate_current"``: the same two-stream layout, with a
      copy of the current latent as target.
    * ``sigma_sampling="uniform"`` (``s = 1``) or ``"clean"`` (``sigma = 0``).
    * ``visual_loss=False``: no denoising term; the noisy-current exposure of
      the action expert is kept.

    Args:
        model: a :class:`~nowwam.modules.NowWAM`.
        visual_target: see above. Defaults to ``"current"``.
        target_offset: frame offset of the future/past target (required for
            those, forbidden otherwise); recorded for data pipelines.
        sigma_sampling: ``"shifted"`` (default), ``"uniform"`` or ``"clean"``.
        shift: the shift ``s`` of ``"shifted"``. Defaults to 0.25.
        visual_loss: include ``loss_denoise``. Defaults to True.
        lambda_vis, lambda_act: term weights (buffers, so schedulers and
            ``state_dict`` see them). Defaults 0.5 and 1.0.
        apply_noiser: draw the visual and action noise here (default). If
            False the batch must already carry both noisers' outputs (e.g. from
            ``loss.visual_noiser`` / ``loss.action_noiser`` used as replay-buffer
            transforms, or applied once per global batch by the trainer);
            ``loss.visual_noiser`` is built with ``sigma_sampling`` / ``shift``
            either way, so those options hold as long as it is the noiser used.
        generator: optional ``torch.Generator`` for the noise and action heads
            (the loss owns its randomness; see :meth:`set_generator`).

    Returns (forward): a TensorDict with exactly :attr:`out_keys`:
    ``loss_action``, ``loss_denoise`` (when ``visual_loss``), and diagnostics
    ``sigma_mean``, ``denoise_mse`` (when ``visual_loss``), ``action_mse``.
    As for TorchRL's losses, :meth:`select_out_keys` keeps only some of them
    and :meth:`reset_out_keys` undoes it.

    ``torch.vmap`` over the loss (a stack of batches, e.g. one per ensemble
    member) works: pass ``randomness=loss.vmap_randomness`` (``"different"``:
    the loss draws noise, which vmap's default ``"error"`` mode refuses; with
    ``apply_noiser=False`` it draws nothing). The data-dependent value checks
    (NaN / inf inputs, :mod:`nowwam.value_checks`) cannot run under a
    ``torch.func`` transform and are skipped there; check the batch before,
    or run a slice eagerly once.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from nowwam.modules import NowWAM
        >>> loss = NowWAMLoss(NowWAM.tiny(chunk_size=4))
        >>> td = TensorDict({
        ...     "observation": {"latent": torch.randn(2, 128, 2, 4), "state": torch.randn(2, 8),
        ...                     "text_embeds": torch.randn(2, 5, 48), "text_mask": torch.ones(2, 5, dtype=torch.bool)},
        ...     "vla_action": {"chunk": torch.randn(2, 4, 7)},
        ...     "action_is_pad": torch.zeros(2, 4, dtype=torch.bool),
        ... }, batch_size=[2])
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_action', 'loss_denoise']
        >>> total = sum(v for k, v in out.items() if k.startswith("loss_"))
        >>> total.backward()
        >>> NowWAMLoss(NowWAM.tiny(chunk_size=4), visual_loss=False).out_keys
        ['loss_action', 'sigma_mean', 'action_mse']
        >>> out = torch.vmap(loss, randomness=loss.vmap_randomness)(torch.stack([td, td]))
        >>> out["loss_action"].shape
        torch.Size([2])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys (defaults follow :mod:`nowwam.keys` / ``torchrl.data.vla``).

        Attributes:
            latent: clean current latent ``[B, C, H, W]``.
            target_latent: future/past latent for the target-stream ablations.
            text_embeds: ``[B, L, D]`` cached text features.
            text_mask: ``bool [B, L]`` valid text tokens.
            state: proprio ``[B, state_dim]`` (set to None for state-free models).
            action: clean (normalised) action chunk ``[B, T, A]``.
            action_is_pad: ``bool [B, T]``, True for padded steps (optional in the batch).
            action_dim_mask: ``bool [A]`` / ``[B, A]`` valid dims (optional in the batch).
            state_dim_mask: ``bool [B, state_dim]`` valid state dims (optional in the batch;
                ``pad_state_dim`` writes it): masked dims reach the model as 0 whatever their
                normalised value, so datasets of several embodiments share one state input.
            noiser: namespace of pre-computed visual noiser outputs (``apply_noiser=False``).
            action_noiser: namespace of pre-computed action noiser outputs
                (``apply_noiser=False``; see ``loss.action_noiser``).
        """

        latent: NestedKey = LATENT_KEY
        target_latent: NestedKey = TARGET_LATENT_KEY
        text_embeds: NestedKey = TEXT_EMBEDS_KEY
        text_mask: NestedKey = TEXT_MASK_KEY
        state: NestedKey | None = STATE_KEY
        action: NestedKey = ACTION_CHUNK_KEY
        action_is_pad: NestedKey = ACTION_IS_PAD_KEY
        action_dim_mask: NestedKey = ACTION_DIM_MASK_KEY
        state_dim_mask: NestedKey = STATE_DIM_MASK_KEY
        noiser: NestedKey = NOISER_NAMESPACE
        action_noiser: NestedKey = "action_noiser"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    #: vmap draws the noise of each slice independently (the loss is random; see the class docstring)
    _vmap_randomness = "different"

    def __init__(
        self,
        model: NowWAM,
        *,
        visual_target: VisualTarget = "current",
        target_offset: int | None = None,
        sigma_sampling: SigmaSampling = "shifted",
        shift: float = 0.25,
        visual_loss: bool = True,
        lambda_vis: float = 0.5,
        lambda_act: float = 1.0,
        apply_noiser: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        self._check_options(visual_target, target_offset, sigma_sampling, shift, visual_loss, lambda_vis, lambda_act,
                            apply_noiser)
        super().__init__()
        self.model = model
        self.visual_target = visual_target
        self.target_offset = target_offset
        self.sigma_sampling = sigma_sampling
        self.visual_loss = bool(visual_loss)
        self.apply_noiser = bool(apply_noiser)
        self.generator = generator
        self._out_keys = None  # derived from visual_loss on first read (TorchRL's LossModule pattern)
        self.register_buffer("lambda_vis", torch.tensor(float(lambda_vis)))
        self.register_buffer("lambda_act", torch.tensor(float(lambda_act)))
        self._noise_level = (
            {"sigma": 0.0} if sigma_sampling == "clean" else {"shift": shift if sigma_sampling == "shifted" else 1.0}
        )
        self._build_noisers()

    def _build_noisers(self) -> None:
        k = self.tensor_keys
        stream_key = k.target_latent if self.visual_target in ("future", "past") else k.latent
        #: draws the visual stream's noise; usable as a replay-buffer transform
        self.visual_noiser = FlowNoiser(stream_key, k.noiser, generator=self.generator, **self._noise_level)
        #: draws the action expert's input and time for the model's head
        self.action_noiser = self.model.head.make_noiser(k.action, k.action_noiser, generator=self.generator)

    def set_generator(self, generator: torch.Generator | None) -> None:
        """Draw all of this loss's randomness (visual and action noise) from ``generator``.

        The noisers keep it, so re-seeding ``generator`` (as the trainer does
        at every step, from ``(seed, step)``) makes the next draws a pure
        function of the seed.

        Examples:
            >>> from nowwam.modules import NowWAM
            >>> loss, g = NowWAMLoss(NowWAM.tiny(chunk_size=4)), torch.Generator()
            >>> loss.set_generator(g)
            >>> loss.visual_noiser.generator is g and loss.action_noiser.generator is g
            True
        """
        self.generator = generator
        self.visual_noiser.generator = generator
        self.action_noiser.generator = generator

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._build_noisers()  # the noisers read and write the renamed keys

    @staticmethod
    def _check_options(visual_target, target_offset, sigma_sampling, shift, visual_loss, lambda_vis, lambda_act,
                       apply_noiser) -> None:
        if visual_target not in _TARGETS:
            raise ValueError(f"NowWAMLoss: visual_target={visual_target!r}; expected one of {_TARGETS}.")
        if sigma_sampling not in _SIGMAS:
            raise ValueError(f"NowWAMLoss: sigma_sampling={sigma_sampling!r}; expected one of {_SIGMAS}.")
        if visual_target in ("future", "past"):
            if not isinstance(target_offset, int) or target_offset <= 0:
                raise ValueError(
                    f"NowWAMLoss: visual_target={visual_target!r} needs a positive int target_offset "
                    f"(frames ahead/behind, e.g. 16), got {target_offset!r}."
                )
        elif target_offset is not None:
            raise ValueError(f"NowWAMLoss: target_offset only applies to 'future'/'past', not {visual_target!r}.")
        if sigma_sampling != "shifted" and shift != 0.25:
            raise ValueError(f"NowWAMLoss: shift={shift} is only used with sigma_sampling='shifted'.")
        if not (math.isfinite(shift) and shift > 0):
            raise ValueError(f"NowWAMLoss: shift must be a finite number > 0, got {shift}.")
        if not visual_loss and visual_target != "current":
            raise ValueError(
                f"NowWAMLoss: visual_target={visual_target!r} without a visual loss adds a stream nothing learns "
                "from or attends to; use visual_loss=True or visual_target='current'."
            )
        if not all(math.isfinite(w) and w >= 0 for w in (lambda_vis, lambda_act)):
            raise ValueError(
                "NowWAMLoss: loss weights must be finite numbers >= 0, "
                f"got lambda_vis={lambda_vis}, lambda_act={lambda_act}."
            )

    @property
    def two_stream(self) -> bool:
        return self.visual_target != "current"

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def out_keys(self) -> list[NestedKey]:
        """The entries :meth:`forward` returns (no ``loss_denoise`` / ``denoise_mse`` without the visual loss)."""
        if self._out_keys is None:
            keys = ["loss_action", "loss_denoise", "sigma_mean", "denoise_mse", "action_mse"]
            self._out_keys = [k for k in keys if self.visual_loss or k not in ("loss_denoise", "denoise_mse")]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values: list[NestedKey]) -> None:
        self._out_keys = list(values)  # select_out_keys / reset_out_keys set it

    def _make_vmap(self) -> None:
        pass  # no vmapped callers are cached: set_vmap_randomness only changes what vmap_randomness reports

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        keys = [k.latent, k.text_embeds, k.text_mask, k.action]
        if k.state is not None:
            keys.append(k.state)
        if self.visual_target in ("future", "past"):
            keys.append(k.target_latent)
        if not self.apply_noiser:
            for ns in (_as_tuple(k.noiser), _as_tuple(k.action_noiser)):
                keys += [ns + ("noisy",), ns + ("sigma",), ns + ("target",)]
        return keys

    # -- helpers ----------------------------------------------------------------------
    def _get(self, td: TensorDictBase, key: NestedKey, what: str, floating: bool = False) -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(
                f"NowWAMLoss: missing {what} at key {key!r} (change it with loss.set_keys({what}=...)); "
                f"batch keys: {sorted(map(str, td.keys(True, True)))}."
            )
        if floating and not torch.is_floating_point(value):
            raise TypeError(f"NowWAMLoss: {what} at key {key!r} must be floating point, got {value.dtype} "
                            "(encode images to latents first; convert integer data with .float()).")
        check_finite("NowWAMLoss", f"{what} at key {key!r}", value)
        return value

    def _noised(self, td: TensorDictBase, noiser: FlowNoiser, clean: torch.Tensor, namespace) -> dict[str, torch.Tensor]:
        if self.apply_noiser:
            return noiser.noise_tensor(clean)
        ns = _as_tuple(namespace)
        return {f: self._get(td, ns + (f,), f"noiser output {ns + (f,)!r}") for f in ("noisy", "sigma", "target")}

    # -- forward ----------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        # under torch.vmap / torch.func a value check would read a batched tensor back to Python (an error)
        if not value_checks_enabled():  # off, or Dynamo tracing (no functorch query in the graph)
            return self._loss(tensordict)
        with value_checks(torch._C._functorch.maybe_current_level() is None):
            return self._loss(tensordict)

    def _loss(self, tensordict: TensorDictBase) -> TensorDict:
        td = tensordict.reshape(-1) if tensordict.batch_dims > 1 else tensordict
        if td.batch_dims != 1:
            raise ValueError(f"NowWAMLoss: expected a batched tensordict, got batch_size={tuple(tensordict.batch_size)}.")
        if td.batch_size[0] == 0:
            raise ValueError("NowWAMLoss: the batch is empty (batch_size=[0]); the loss of no samples is undefined.")
        k = self.tensor_keys
        latent = self._get(td, k.latent, "latent", floating=True)
        text = self._get(td, k.text_embeds, "text_embeds", floating=True)
        text_mask = self._get(td, k.text_mask, "text_mask")
        state = self._get(td, k.state, "state", floating=True) if k.state is not None else None
        if state is not None:
            state = mask_state(state, td.get(k.state_dim_mask, None))
        actions = self._get(td, k.action, "action", floating=True)
        is_pad = td.get(k.action_is_pad, None)
        dim_mask = td.get(k.action_dim_mask, None)

        if self.visual_target in ("current", "separate_current"):
            stream = latent  # separate_current: the same frame, as its own (target) stream
        else:
            stream = self._get(td, k.target_latent, f"{self.visual_target} target latent")
        noised = self._noised(td, self.visual_noiser, stream, k.noiser)
        act = self._noised(td, self.action_noiser, actions, k.action_noiser)
        if self.two_stream:
            out = self.model(latent, text, text_mask, noised["sigma"], state, act["noisy"], act["sigma"],
                             target_latent=noised["noisy"])
        else:
            out = self.model(noised["noisy"], text, text_mask, noised["sigma"], state, act["noisy"], act["sigma"],
                             compute_velocity=self.visual_loss)
        action_target = self.model.head.expert_target(actions, act)
        # the head may weight samples by their action time (RoboCasa: bell-shaped in t)
        weight = self.model.head.loss_weight(act["sigma"])
        action_mse = masked_action_mse(out.action_prediction, action_target, is_pad, dim_mask, sample_weight=weight)
        result = TensorDict(
            {
                "loss_action": self.lambda_act * action_mse,
                "sigma_mean": noised["sigma"].detach().float().mean(),
                "action_mse": action_mse.detach(),
            },
            batch_size=[],
        )
        if self.visual_loss:
            denoise_mse = per_sample_mse(out.velocity, noised["target"]).mean()
            result["loss_denoise"] = self.lambda_vis * denoise_mse
            result["denoise_mse"] = denoise_mse.detach()
        return result
