"""Calibration: centre a trajectory and rotate its principal direction onto +x.

The fit (centre, principal direction) uses only the samples it is given: a whole
trajectory offline, or the buffer of the first ``l`` samples online. Applying it is
stateless and sample-by-sample, so the offline and the streaming paths share it.

PC1 sign convention (used by the labels and by calibration alike): the principal
direction is oriented so that its largest-magnitude component is positive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


def masked_mean_cov(positions: torch.Tensor, valid: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``[..., 3]`` and covariance ``[..., 3, 3]`` of ``positions [..., T, 3]`` over valid samples."""
    if valid is None:
        valid = torch.isfinite(positions).all(-1)
    weights = valid.to(positions.dtype).unsqueeze(-1)
    count = weights.sum(-2).clamp(min=1.0)
    filled = torch.where(valid.unsqueeze(-1), positions, torch.zeros_like(positions))
    mean = filled.sum(-2) / count
    centred = (filled - mean.unsqueeze(-2)) * weights
    cov = centred.transpose(-1, -2) @ centred / count.unsqueeze(-1)
    return mean, cov


def orient_like_labels(direction: torch.Tensor, frame: torch.Tensor | None = None) -> torch.Tensor:
    """Flip ``direction [..., 3]`` so that its largest-magnitude component *in the lab frame*
    is positive (the PC1 sign convention). ``frame [..., 3, 3]`` rotates lab coordinates into
    the frame ``direction`` is expressed in (None: it is in the lab frame already)."""
    lab = direction if frame is None else (frame.transpose(-1, -2) @ direction.unsqueeze(-1)).squeeze(-1)
    largest = lab.gather(-1, lab.abs().argmax(-1, keepdim=True))
    return direction * torch.where(largest < 0, -1.0, 1.0).to(direction.dtype)


def principal_direction(cov: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit PC1 ``[..., 3]`` of a covariance (sign convention above) and its share of the variance."""
    eigenvalues, eigenvectors = torch.linalg.eigh(cov)
    direction = orient_like_labels(eigenvectors[..., :, -1])
    share = eigenvalues[..., -1] / eigenvalues.sum(-1).clamp(min=torch.finfo(cov.dtype).tiny)
    return direction, share


def _skew(v: torch.Tensor) -> torch.Tensor:
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack(
        [torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2
    )


def rotation_onto_x(direction: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Rotation matrices ``[..., 3, 3]`` taking unit vectors ``direction [..., 3]`` onto +x.

    Rodrigues' formula with v = p x e_x, s = |v|, c = p . e_x:
    R = I + [v]x + [v]x^2 (1 - c) / s^2. (The paper prints V = [p]x, s = |p|: a typo.)
    p ~ +x gives the identity; p ~ -x gives the half-turn about an axis orthogonal to p.
    """
    direction = direction / direction.norm(dim=-1, keepdim=True)
    x, y, z = direction.unbind(-1)
    zero = torch.zeros_like(x)
    v = torch.stack([zero, z, -y], -1)  # p x e_x, written out (a step of every online feature update)
    s2 = (v * v).sum(-1)
    c = x
    eye = torch.eye(3, dtype=direction.dtype, device=direction.device).expand(direction.shape[:-1] + (3, 3))
    vx = _skew(v)
    factor = ((1 - c) / s2.clamp(min=eps**2)).unsqueeze(-1).unsqueeze(-1)
    general = eye + vx + vx @ vx * factor
    # Antiparallel: half-turn about u, a unit vector orthogonal to p (R = 2uu^T - I):
    # p x e_z, or p x e_x where p is close to e_z.
    u = torch.stack([y, -x, zero], -1)
    u = torch.where((u.norm(dim=-1, keepdim=True) < 1e-3), v, u)
    u = u / u.norm(dim=-1, keepdim=True)
    half_turn = 2 * u.unsqueeze(-1) * u.unsqueeze(-2) - eye
    degenerate = (s2 < eps**2).unsqueeze(-1).unsqueeze(-1)
    return torch.where(degenerate, torch.where((c > 0).unsqueeze(-1).unsqueeze(-1), eye, half_turn), general)


@dataclass
class Calibration:
    """Centre ``[..., 3]`` and rotation ``[..., 3, 3]`` of a batch of trajectories."""

    centre: torch.Tensor  # or numpy arrays (:meth:`numpy`)
    rotation: torch.Tensor
    variance_share: torch.Tensor

    @classmethod
    def fit(cls, positions: torch.Tensor, samples: int | None = None) -> "Calibration":
        """Fit on ``positions [..., T, 3]`` — all of it, or only its first ``samples`` samples.

        NaN samples (occlusions) are ignored.
        """
        if samples is not None:
            positions = positions[..., :samples, :]
        valid = torch.isfinite(positions).all(-1)
        centre, cov = masked_mean_cov(positions, valid)
        direction, share = principal_direction(cov)
        return cls(centre=centre, rotation=rotation_onto_x(direction), variance_share=share)

    def numpy(self) -> "Calibration":
        """The same calibration as float64 numpy arrays, whose :meth:`apply` takes numpy positions
        (the live step's input, without the tensor operations' dispatch)."""
        return Calibration(*(t.detach().cpu().double().numpy() for t in (self.centre, self.rotation, self.variance_share)))

    def apply(self, positions: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        """Calibrated positions: R (x - c). ``positions`` is ``[..., 3]`` (one sample) or ``[..., T, 3]``,
        of the calibration's kind (tensors, or numpy arrays after :meth:`numpy`)."""
        centre, rotation = self.centre, self.rotation
        if positions.ndim == centre.ndim:
            return ((positions - centre)[..., None, :] @ rotation.swapaxes(-1, -2))[..., 0, :]
        return (positions - centre[..., None, :]) @ rotation.swapaxes(-1, -2)
