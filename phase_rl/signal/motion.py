"""Synthetic 3-D motion from a phase, with the shape of a reference trajectory (the paper's eq.).

    x = (alpha_x + beta_x cos(theta), alpha_y + beta_y sin(theta), alpha_z) + N(0, sigma^2) per axis

alpha is the mid-range and beta_x = range(x) / 2, beta_y = range(y) / 6 of the reference
trajectory *after calibration* (its movement axis on +x), so that theta = 0 falls at the
maximum of the principal axis, as in the labels.
"""

from __future__ import annotations

import torch

from phase_rl.signal.calibration import Calibration


def reference_parameters(positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(alpha ``[3]``, beta ``[3]``) from a reference trajectory ``[T, 3]`` (metres, NaN = gap)."""
    calibrated = Calibration.fit(positions.double()).apply(positions.double())
    seen = calibrated[torch.isfinite(calibrated).all(-1)]
    low, high = seen.min(0).values, seen.max(0).values
    alpha = (low + high) / 2
    beta = torch.stack([(high[0] - low[0]) / 2, (high[1] - low[1]) / 6, torch.zeros((), dtype=low.dtype)])
    return alpha, beta


def ellipse_from_phase(phase: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """Noise-free positions ``[..., 3]`` for phases ``[...]``."""
    alpha, beta = alpha.to(phase), beta.to(phase)
    return torch.stack(
        [alpha[0] + beta[0] * torch.cos(phase), alpha[1] + beta[1] * torch.sin(phase), alpha[2].expand_as(phase)], -1
    )


def motion_from_phase(
    phase: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor, noise: float, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Positions ``[..., 3]`` for phases ``[...]``; ``noise`` is the std in metres."""
    clean = ellipse_from_phase(phase, alpha, beta)
    if noise > 0:
        clean = clean + noise * torch.randn(clean.shape, generator=generator, dtype=clean.dtype, device=clean.device)
    return clean
