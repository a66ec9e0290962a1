"""Batches of labelled trajectories and the windows the estimator is trained on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from phase_rl.data.trajectory import Trajectory
from phase_rl.errors import PhaseRLError
from phase_rl.signal.labels import phase_labels


@dataclass
class LabelledBatch:
    """Trajectories padded to a common length, with their offline phase labels.

    ``positions [N, T, 3]`` (float64, metres, NaN = occluded or padding), ``labels [N, T]``
    (NaN on padding), ``observed [N, T]`` (a real, seen sample).
    """

    positions: torch.Tensor
    labels: torch.Tensor
    observed: torch.Tensor
    lengths: torch.Tensor
    rate: float
    names: list[str]

    @classmethod
    def from_trajectories(cls, trajectories: list[Trajectory]) -> "LabelledBatch":
        if not trajectories:
            raise PhaseRLError("no trajectories to label (empty split?)")
        rates = {t.rate for t in trajectories}
        if len(rates) > 1:
            raise PhaseRLError(f"trajectories have different rates {sorted(rates)}; resample them first")
        length = max(len(t) for t in trajectories)
        positions = np.full((len(trajectories), length, 3), np.nan)
        labels = np.full((len(trajectories), length), np.nan)
        for i, trajectory in enumerate(trajectories):
            positions[i, : len(trajectory)] = trajectory.positions
            labels[i, : len(trajectory)] = phase_labels(torch.from_numpy(trajectory.positions), trajectory.rate).numpy()
        positions = torch.from_numpy(positions)
        return cls(
            positions=positions,
            labels=torch.from_numpy(labels),
            observed=torch.isfinite(positions).all(-1),
            lengths=torch.tensor([len(t) for t in trajectories]),
            rate=rates.pop(),
            names=[t.name for t in trajectories],
        )

    def scoring_mask(self, score_from_s: float, edge_s: float) -> torch.Tensor:
        """Samples that are scored: seen, from ``score_from_s`` to ``edge_s`` before the end."""
        t = torch.arange(self.positions.shape[1])
        start = int(round(score_from_s * self.rate))
        end = self.lengths.unsqueeze(1) - int(round(edge_s * self.rate))
        return self.observed & (t >= start) & (t < end)


def run_length(valid: torch.Tensor) -> torch.Tensor:
    """Length ``[..., T]`` of the run of consecutive True values of ``valid`` ending at each sample."""
    counts = torch.zeros(valid.shape, dtype=torch.long)
    running = torch.zeros(valid.shape[:-1], dtype=torch.long)
    for t in range(valid.shape[-1]):
        running = torch.where(valid[..., t], running + 1, torch.zeros_like(running))
        counts[..., t] = running
    return counts


def window_indices(valid_features: torch.Tensor, labels: torch.Tensor, window: int) -> torch.Tensor:
    """``[K, 2]`` (trajectory, end sample) of every window of ``window`` consecutive valid features."""
    usable = (run_length(valid_features) >= window) & torch.isfinite(labels)
    return usable.nonzero()


def gather_windows(features: torch.Tensor, index: torch.Tensor, window: int) -> torch.Tensor:
    """Windows ``[K, window, F]`` ending at ``index [K, 2]`` of ``features [N, T, F]``."""
    offsets = torch.arange(-window + 1, 1)
    return features[index[:, :1], index[:, 1:] + offsets]
