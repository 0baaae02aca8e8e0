"""A reusable flow-matching noiser, written as a TorchRL :class:`Transform`.

It knows nothing about NowWAM: give it the key of any clean tensor (an image
latent, an action chunk, ...) and it writes, under its own namespace, one point
of the rectified-flow trajectory per sample together with everything a loss
needs to supervise it.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.tensor_specs import Composite, Unbounded
from torchrl.envs.transforms import Transform

from nowwam.batch_slice import draw_global
from nowwam.keys import LATENT_KEY, NOISER_NAMESPACE
from nowwam.modules.flow import interpolate, sample_sigma, velocity_target
from nowwam.modules.checks import check_finite

__all__ = ["FlowNoiser"]

_OUT_FIELDS = ("noisy", "sigma", "noise", "target")


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


class FlowNoiser(Transform):
    """Sample a noise level per sample and noise a clean tensor along the flow.

    For every element of the tensordict's batch it draws ``u ~ U(0, 1)``, sets
    ``sigma = s*u / (1 + (s-1)*u)`` and writes

    * ``(namespace, "noisy")``: ``(1 - sigma) * x + sigma * eps``
    * ``(namespace, "sigma")``: ``sigma`` with the tensordict's batch shape
    * ``(namespace, "noise")``: ``eps ~ N(0, I)``
    * ``(namespace, "target")``: the velocity ``eps - x``

    The clean input is left untouched. Sampling does not look at
    ``self.training`` nor at TorchRL's exploration type, so the transform
    behaves the same inside a :class:`~torchrl.objectives.LossModule` forward
    (which runs under deterministic exploration), a replay buffer, an env, or a
    :class:`~tensordict.nn.TensorDictSequential`.

    Args:
        in_key: key of the clean tensor ``[*batch, *feature]``. Defaults to
            ``("observation", "latent")``.
        namespace: root key of the outputs. Defaults to ``"noiser"``.
        shift: the timestep shift ``s``; 1 is uniform, ``< 1`` favours low
            noise. Defaults to 0.25 (NowWAM's visual stream).
        sigma: if given, every sample uses this fixed level (``0.0`` is the
            clean-only ablation). Mutually exclusive with a non-default
            ``shift``.
        generator: optional ``torch.Generator`` for reproducible draws.
        check_finite: raise if the clean input holds NaN/inf. Defaults to True.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> noiser = FlowNoiser(in_key="x", shift=1.0, generator=torch.Generator().manual_seed(0))
        >>> td = noiser(TensorDict({"x": torch.zeros(4, 3)}, batch_size=[4]))
        >>> td["noiser", "noisy"].shape, td["noiser", "sigma"].shape
        (torch.Size([4, 3]), torch.Size([4]))
        >>> torch.allclose(td["noiser", "target"], td["noiser", "noise"] - td["x"])
        True

        As a replay-buffer transform, each sampled batch gets fresh noise:

        >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
        >>> rb = ReplayBuffer(storage=LazyTensorStorage(8), batch_size=2, transform=FlowNoiser(in_key="x"))
        >>> _ = rb.extend(TensorDict({"x": torch.randn(8, 3)}, batch_size=[8]))
        >>> rb.sample()["noiser", "noisy"].shape
        torch.Size([2, 3])
    """

    def __init__(
        self,
        in_key: NestedKey = LATENT_KEY,
        namespace: NestedKey = NOISER_NAMESPACE,
        *,
        shift: float = 0.25,
        sigma: float | None = None,
        generator: torch.Generator | None = None,
        check_finite: bool = True,
    ) -> None:
        if not (math.isfinite(shift) and shift > 0):
            raise ValueError(f"FlowNoiser: shift must be a finite number > 0, got {shift}.")
        if sigma is not None and not 0.0 <= float(sigma) <= 1.0:  # also False for NaN
            raise ValueError(f"FlowNoiser: fixed sigma must lie in [0, 1], got {sigma}.")
        if sigma is not None and shift != 0.25:
            raise ValueError(f"FlowNoiser: give either a fixed sigma ({sigma}) or a shift ({shift}), not both; "
                             "a fixed sigma ignores the shift.")
        ns = _as_tuple(namespace)
        out_keys = [ns + (f,) for f in _OUT_FIELDS]
        super().__init__(in_keys=[in_key], out_keys=out_keys)
        self.namespace = ns
        self.shift = float(shift)
        self.fixed_sigma = None if sigma is None else float(sigma)
        self.generator = generator
        self.check_finite = check_finite

    @classmethod
    def clean_only(cls, in_key: NestedKey = LATENT_KEY, namespace: NestedKey = NOISER_NAMESPACE) -> "FlowNoiser":
        """A noiser that always returns the clean endpoint (``sigma = 0``)."""
        return cls(in_key, namespace, sigma=0.0)

    # -- keys -----------------------------------------------------------------
    def key(self, field: str) -> tuple[str, ...]:
        """Full output key of ``field`` in ``("noisy", "sigma", "noise", "target")``."""
        if field not in _OUT_FIELDS:
            raise KeyError(f"FlowNoiser has no output field {field!r}; expected one of {_OUT_FIELDS}.")
        return self.namespace + (field,)

    # -- core -----------------------------------------------------------------
    def sample_sigma(self, batch_shape: Sequence[int], device: torch.device) -> torch.Tensor:
        """One noise level per batch element (fixed, or drawn with the shift)."""
        if self.fixed_sigma is not None:
            return torch.full(tuple(batch_shape), self.fixed_sigma, device=device)
        shape = tuple(batch_shape)
        if not shape:
            return sample_sigma(shape, self.shift, generator=self.generator, device=device)
        # in a per-rank slice: drawn for the global batch, this slice's rows kept (nowwam.batch_slice)
        return draw_global(lambda n: sample_sigma((n, *shape[1:]), self.shift, generator=self.generator,
                                                  device=device), shape[0])

    def _noise_like(self, x: torch.Tensor) -> torch.Tensor:
        if self.generator is None:
            if x.ndim == 0:
                return torch.randn_like(x)
            return draw_global(lambda n: torch.randn((n, *x.shape[1:]), device=x.device, dtype=x.dtype), x.shape[0])
        gen = self.generator
        if x.ndim == 0:
            return torch.randn(x.shape, generator=gen, device=gen.device, dtype=x.dtype).to(x.device)
        return draw_global(lambda n: torch.randn((n, *x.shape[1:]), generator=gen, device=gen.device, dtype=x.dtype),
                           x.shape[0]).to(x.device)

    def _noise(self, tensordict: TensorDictBase) -> TensorDictBase:
        in_key = self.in_keys[0]
        x = tensordict.get(in_key, None)
        if x is None:
            raise KeyError(
                f"FlowNoiser: missing clean input at key {in_key!r}; "
                f"available keys: {sorted(map(str, tensordict.keys(True, True)))}."
            )
        if not torch.is_floating_point(x):
            raise TypeError(f"FlowNoiser: input {in_key!r} must be floating point, got {x.dtype}.")
        batch_shape = tensordict.batch_size
        if x.shape[: len(batch_shape)] != batch_shape:
            raise ValueError(
                f"FlowNoiser: input {in_key!r} of shape {tuple(x.shape)} does not start with "
                f"the tensordict batch shape {tuple(batch_shape)}."
            )
        if self.check_finite:
            check_finite("FlowNoiser", f"input {in_key!r}", x)
        for field, value in self.noise_tensor(x, batch_shape).items():
            tensordict.set(self.key(field), value)
        return tensordict

    def noise_tensor(self, x: torch.Tensor, batch_shape: Sequence[int] | None = None) -> dict[str, torch.Tensor]:
        """Noise a bare tensor; returns ``{"noisy", "sigma", "noise", "target"}``.

        ``batch_shape`` (default: the first dim of ``x``) gets one sigma per element.
        """
        batch_shape = tuple(x.shape[:1] if batch_shape is None else batch_shape)
        sigma = self.sample_sigma(batch_shape, x.device).to(x.dtype)
        noise = self._noise_like(x)
        return dict(zip(_OUT_FIELDS, (interpolate(x, noise, sigma), sigma, noise, velocity_target(x, noise))))

    # Transform hooks: standalone / replay buffer / TensorDictSequential go through
    # ``forward``; env steps through ``_call``; env resets through ``_reset``.
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._noise(tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._noise(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._noise(tensordict_reset)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        in_spec = observation_spec[self.in_keys[0]]
        batch = observation_spec.shape
        for field in _OUT_FIELDS:
            shape = batch if field == "sigma" else in_spec.shape
            observation_spec[self.key(field)] = Unbounded(shape=shape, dtype=in_spec.dtype, device=in_spec.device)
        return observation_spec

    def __repr__(self) -> str:
        level = f"sigma={self.fixed_sigma}" if self.fixed_sigma is not None else f"shift={self.shift}"
        return f"{type(self).__name__}(in_key={self.in_keys[0]!r}, namespace={self.namespace!r}, {level})"
