"""Offline ground-truth phase: centre -> PCA -> PC1 projection -> Hilbert phase.

Edge effects: the analytic signal of a finite record is distorted near both ends. The
projection is extended at each end by its mirror image (``edge_pad_s`` seconds, even
reflection) before the Hilbert transform and the padding is cropped afterwards; scoring
additionally skips the first and last second of every trajectory (see docs/decisions/001-signal-conventions.md).
Gaps (NaN samples) are filled by linear interpolation for labelling only.
"""

from __future__ import annotations

import numpy as np
import scipy.signal
import torch

from phase_rl.signal.calibration import masked_mean_cov, principal_direction


def fill_gaps(values: np.ndarray) -> np.ndarray:
    """Linearly interpolate NaN runs of ``values [..., T]`` along the last axis (edges held)."""
    values = np.array(values, dtype=np.float64, copy=True)
    flat = values.reshape(-1, values.shape[-1])
    index = np.arange(values.shape[-1])
    for row in flat:
        bad = ~np.isfinite(row)
        if bad.any() and (~bad).any():
            row[bad] = np.interp(index[bad], index[~bad], row[~bad])
    return values


def project_on_pc1(positions: torch.Tensor) -> torch.Tensor:
    """Centred projection ``[..., T]`` of ``positions [..., T, 3]`` on PC1 (NaN where occluded)."""
    centre, cov = masked_mean_cov(positions)
    direction, _ = principal_direction(cov)
    return ((positions - centre.unsqueeze(-2)) * direction.unsqueeze(-2)).sum(-1)


def hilbert_phase(signal: torch.Tensor, rate: float, edge_pad_s: float = 2.0) -> torch.Tensor:
    """Instantaneous phase ``[..., T]`` of a zero-mean signal ``[..., T]`` (scipy's Hilbert transform)."""
    values = fill_gaps(signal.detach().cpu().double().numpy())
    pad = int(min(round(edge_pad_s * rate), values.shape[-1] - 1))
    if pad > 0:
        values = np.pad(values, [(0, 0)] * (values.ndim - 1) + [(pad, pad)], mode="reflect")
    analytic = scipy.signal.hilbert(values, axis=-1)
    if pad > 0:
        analytic = analytic[..., pad:-pad]
    return torch.from_numpy(np.angle(analytic)).to(signal.dtype if signal.is_floating_point() else torch.float64)


def phase_labels(positions: torch.Tensor, rate: float, edge_pad_s: float = 2.0) -> torch.Tensor:
    """Ground-truth phase ``[..., T]`` of 3-D trajectories ``[..., T, 3]``; theta = 0 at the PC1 maximum."""
    return hilbert_phase(project_on_pc1(positions), rate, edge_pad_s)
