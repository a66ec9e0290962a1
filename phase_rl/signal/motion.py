"""Synthetic 3-D motion from a phase, with the shape of a reference trajectory (the paper's eq.).

    x = (alpha_x + beta_x cos(theta), alpha_y + beta_y sin(theta), alpha_z) + N(0, sigma^2) per axis

alpha is the mid-range and beta_x = range(x) / 2, beta_y = range(y) / 6 of the reference
trajectory *after calibration* (its movement axis on +x), so that theta = 0 falls at the
maximum of the principal axis, as in the labels.

Human-like strokes replace ``(cos theta, sin theta)`` by a tabulated waveform per oscillator
(``waveform [M, 2, K]`` on the phase grid ``2 pi k / K``, e.g.
:func:`phase_rl.data.synthetic.stroke_waveforms`), linearly interpolated: the synthetic
generator's stroke shapes driven by the oscillators' phases.
"""

from __future__ import annotations

import numpy as np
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


def ellipse_from_phase_numpy(phase: np.ndarray | float, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """:func:`ellipse_from_phase` for numpy arrays and floats (the live agent's per-sample path)."""
    phase = np.asarray(phase)
    positions = np.empty((*phase.shape, 3), dtype=np.result_type(phase, alpha, beta))
    positions[..., 0] = alpha[0] + beta[0] * np.cos(phase)
    positions[..., 1] = alpha[1] + beta[1] * np.sin(phase)
    positions[..., 2] = alpha[2]
    return positions


def stroke_from_phase(phase: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor, waveform: torch.Tensor) -> torch.Tensor:
    """Noise-free positions ``[..., M, 3]`` for phases ``[..., M]``: ``alpha + beta * (w_0, w_1, 0)``
    with oscillator m's waveform ``waveform[m] [2, K]`` interpolated at its phase."""
    samples = waveform.shape[-1]
    where = torch.remainder(phase.double(), 2 * torch.pi) * (samples / (2 * torch.pi))
    low = where.floor()
    fraction = (where - low).to(phase.dtype)
    low = low.long() % samples
    high = (low + 1) % samples
    table = waveform.to(phase).expand(*phase.shape[:-1], *waveform.shape)  # [..., M, 2, K]

    def at(index: torch.Tensor) -> torch.Tensor:
        return torch.gather(table, -1, index.unsqueeze(-1).unsqueeze(-1).expand(*index.shape, 2, 1)).squeeze(-1)

    shape = at(low) * (1 - fraction).unsqueeze(-1) + at(high) * fraction.unsqueeze(-1)  # [..., M, 2]
    alpha, beta = alpha.to(phase), beta.to(phase)
    return torch.cat([alpha[:2] + beta[:2] * shape, alpha[2].expand(*phase.shape, 1)], -1)


def motion_from_phase(
    phase: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor, noise: float, generator: torch.Generator | None = None,
    waveform: torch.Tensor | None = None,
) -> torch.Tensor:
    """Positions ``[..., 3]`` for phases ``[...]``; ``noise`` is the std in metres; ``waveform``
    (``[M, 2, K]``, phases ``[..., M]``): human-like strokes instead of the ellipse."""
    clean = ellipse_from_phase(phase, alpha, beta) if waveform is None else stroke_from_phase(phase, alpha, beta, waveform)
    if noise > 0:
        clean = clean + noise * torch.randn(clean.shape, generator=generator, dtype=clean.dtype, device=clean.device)
    return clean
