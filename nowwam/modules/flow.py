"""Small, stateless rectified-flow helpers.

Everything here is a pure function of tensors so that noisers, losses and
samplers (ours or anyone's) can share one definition of the flow trajectory::

    x_sigma = (1 - sigma) * x + sigma * noise        sigma in [0, 1]
    velocity = noise - x                              d x_sigma / d sigma

``sigma = 0`` is the clean endpoint and ``sigma = 1`` pure noise, the convention
diffusers uses for FLUX.2.
"""
from __future__ import annotations

import torch

__all__ = [
    "shift_sigma",
    "sample_sigma",
    "interpolate",
    "velocity_target",
    "euler_sigmas",
    "euler_step",
    "logit_normal_sigma",
    "broadcast_like",
]


def shift_sigma(u: torch.Tensor, shift: float) -> torch.Tensor:
    """Map ``u`` in ``[0, 1]`` through the timestep shift ``s*u / (1 + (s-1)*u)``.

    ``shift == 1`` is the identity, ``shift < 1`` pushes mass towards the clean
    end (the NowWAM visual stream uses 0.25), ``shift > 1`` towards pure noise
    (SD3-style action flow uses 5).

    Examples:
        >>> import torch
        >>> shift_sigma(torch.tensor([0.0, 0.5, 1.0]), 0.25)
        tensor([0.0000, 0.2000, 1.0000])
    """
    if not shift > 0 or shift == float("inf"):  # also rejects NaN
        raise ValueError(f"shift must be a finite number > 0, got {shift}")
    return shift * u / (1.0 + (shift - 1.0) * u)


def sample_sigma(
    batch_shape: torch.Size | tuple[int, ...],
    shift: float = 1.0,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Draw ``u ~ U(0, 1)`` and return ``shift_sigma(u, shift)``.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> s = sample_sigma((1000,), 0.25, generator=g)
        >>> bool((s >= 0).all() and (s <= 1).all()), round(float(s.mean()), 1)
        (True, 0.3)
    """
    gen_device = generator.device if generator is not None else device
    u = torch.rand(tuple(batch_shape), generator=generator, device=gen_device, dtype=dtype)
    return shift_sigma(u, shift).to(device) if device is not None else shift_sigma(u, shift)


def logit_normal_sigma(
    batch_shape: torch.Size | tuple[int, ...] | int,
    *,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Logit-normal noise levels ``sigmoid(n)``, ``n ~ N(0, 1)`` (SD3 / FLUX): most weight mid-path.

    Examples:
        >>> s = logit_normal_sigma(1000, generator=torch.Generator().manual_seed(0))
        >>> bool((s > 0).all() and (s < 1).all()), round(float(s.mean()), 1)
        (True, 0.5)
    """
    shape = (batch_shape,) if isinstance(batch_shape, int) else tuple(batch_shape)
    return torch.sigmoid(torch.randn(shape, generator=generator))


def broadcast_like(sigma: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Append singleton dims to a per-sample ``sigma`` so it broadcasts over ``x``."""
    return sigma.reshape(*sigma.shape, *([1] * (x.ndim - sigma.ndim)))


def interpolate(x: torch.Tensor, noise: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Point on the flow trajectory: ``(1 - sigma) * x + sigma * noise``.

    ``sigma`` has the batch shape of ``x`` (one level per sample).

    Examples:
        >>> x, n = torch.ones(2, 3), torch.zeros(2, 3)
        >>> interpolate(x, n, torch.tensor([0.0, 0.25]))
        tensor([[1.0000, 1.0000, 1.0000],
                [0.7500, 0.7500, 0.7500]])
    """
    s = broadcast_like(sigma, x).to(x.dtype)
    return (1.0 - s) * x + s * noise


def velocity_target(x: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """Flow-matching regression target ``noise - x``."""
    return noise - x


def euler_sigmas(num_steps: int, shift: float = 1.0, device=None) -> torch.Tensor:
    """Decreasing sigma grid from 1 to 0 (``num_steps + 1`` points) for Euler sampling.

    Examples:
        >>> euler_sigmas(4)
        tensor([1.0000, 0.7500, 0.5000, 0.2500, 0.0000])
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    u = torch.linspace(1.0, 0.0, num_steps + 1, device=device)
    return shift_sigma(u, shift)


def euler_step(x: torch.Tensor, velocity: torch.Tensor, sigma: torch.Tensor, sigma_next: torch.Tensor) -> torch.Tensor:
    """One Euler step of ``dx / dsigma = velocity`` from ``sigma`` to ``sigma_next`` (scalars).

    Examples:
        >>> x = torch.ones(2)
        >>> for s, s_next in zip(euler_sigmas(2)[:-1], euler_sigmas(2)[1:]):
        ...     x = euler_step(x, torch.ones(2), s, s_next)  # constant velocity 1 from sigma 1 to 0
        >>> x
        tensor([0., 0.])
    """
    return x + (sigma_next - sigma) * velocity
