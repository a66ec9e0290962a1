"""Estimator features, one sample at a time: calibrated position and velocity.

One implementation serves every caller: the supervised dataset, the online evaluation,
``OnlinePhaseEstimator`` and the env's ``PhaseEstimator`` transform all advance the same
:class:`FeatureState` with :func:`feature_step`; :func:`features_offline` is that step in a
loop over time. That is what rules out training/serving skew.

Two scalings (``FeatureConfig.scale``):

* ``"none"`` — the paper: features are the calibrated position (m) and velocity (m/s); the
  min-max :class:`Normaliser` fitted on train+val does the rest.
* ``"running"`` — causal adaptive scaling: a running centre and a running RMS amplitude
  (exponential, time constant ``time_constant_s``) are tracked per trajectory, and position
  and velocity are divided by that amplitude. It makes the features invariant to a person's
  amplitude and removes slow centre drift and the centre error of a short calibration buffer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

FEATURE_DIM = 6


@dataclass
class FeatureConfig:
    """How positions become features (saved with every checkpoint)."""

    scale: str = "running"
    time_constant_s: float = 2.0
    prior_amplitude_m: float = 0.1

    def __post_init__(self) -> None:
        if self.scale not in ("none", "running"):
            raise ValueError(f"features.scale must be 'none' or 'running', got {self.scale!r}")


@dataclass
class FeatureState:
    """Per-trajectory streaming state; every tensor has the batch shape ``[...]`` in front."""

    last_position: torch.Tensor  # [..., 3] last valid calibrated position
    gap: torch.Tensor  # [...] samples since the last valid one (0 before the first)
    centre: torch.Tensor  # [..., 3] running centre ("running" scale)
    mean_square: torch.Tensor  # [...] running mean squared distance to the centre

    @classmethod
    def initial(cls, batch_shape, config: FeatureConfig, dtype=torch.float32, device=None) -> "FeatureState":
        return cls(
            last_position=torch.zeros(*batch_shape, 3, dtype=dtype, device=device),
            gap=torch.zeros(*batch_shape, dtype=torch.long, device=device),
            centre=torch.zeros(*batch_shape, 3, dtype=dtype, device=device),
            mean_square=torch.full(tuple(batch_shape), config.prior_amplitude_m**2 / 2, dtype=dtype, device=device),
        )

    def reset_where(self, mask: torch.Tensor, config: FeatureConfig) -> None:
        """Reset, in place, the entries where ``mask [...]`` is True."""
        fresh = FeatureState.initial(mask.shape, config, self.last_position.dtype, self.last_position.device)
        for name in ("last_position", "gap", "centre", "mean_square"):
            old, new = getattr(self, name), getattr(fresh, name)
            m = mask.reshape(mask.shape + (1,) * (old.dim() - mask.dim()))
            setattr(self, name, torch.where(m, new, old))


def feature_step(
    state: FeatureState, position: torch.Tensor, rate: float, config: FeatureConfig
) -> tuple[torch.Tensor, torch.Tensor, FeatureState]:
    """Advance by one calibrated sample ``position [..., 3]`` (NaN = occluded).

    Returns ``features [..., 6]`` (position, velocity), ``valid [...]`` (a finite sample
    with a valid predecessor, so a velocity exists) and the new state.
    """
    seen = torch.isfinite(position).all(-1)
    has_previous = state.gap > 0
    steps = state.gap.clamp(min=1).to(position.dtype).unsqueeze(-1)
    velocity = (position - state.last_position) * (rate / steps)
    valid = seen & has_previous

    centre, mean_square = state.centre, state.mean_square
    if config.scale == "running":
        alpha = 1.0 - math.exp(-1.0 / (config.time_constant_s * rate))
        safe = torch.where(seen.unsqueeze(-1), position, centre)
        centre = centre + alpha * (safe - centre)
        mean_square = mean_square + alpha * (((safe - centre) ** 2).sum(-1) - mean_square) * seen.to(position.dtype)
        amplitude = torch.sqrt(2 * mean_square).unsqueeze(-1)
        features = torch.cat([(position - centre) / amplitude, velocity / amplitude], -1)
    else:
        features = torch.cat([position, velocity], -1)
    features = torch.where(valid.unsqueeze(-1), features, torch.full_like(features, float("nan")))

    new_state = FeatureState(
        last_position=torch.where(seen.unsqueeze(-1), position, state.last_position),
        gap=torch.where(seen, torch.ones_like(state.gap), torch.where(has_previous, state.gap + 1, state.gap)),
        centre=centre,
        mean_square=mean_square,
    )
    return features, valid, new_state


def features_offline(positions: torch.Tensor, rate: float, config: FeatureConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Features ``[..., T, 6]`` and validity ``[..., T]`` of calibrated ``positions [..., T, 3]``."""
    state = FeatureState.initial(positions.shape[:-2], config, positions.dtype, positions.device)
    features, valid = [], []
    for t in range(positions.shape[-2]):
        f, v, state = feature_step(state, positions[..., t, :], rate, config)
        features.append(f)
        valid.append(v)
    return torch.stack(features, -2), torch.stack(valid, -1)


@dataclass
class Normaliser:
    """Min-max scaling of each feature to [-1, 1], fitted on train+val features only."""

    low: torch.Tensor
    high: torch.Tensor

    @classmethod
    def fit(cls, features: torch.Tensor) -> "Normaliser":
        flat = features.reshape(-1, features.shape[-1])
        flat = flat[torch.isfinite(flat).all(-1)]
        low, high = flat.min(0).values, flat.max(0).values
        return cls(low=low, high=torch.maximum(high, low + 1e-6))

    @classmethod
    def identity(cls, dim: int = FEATURE_DIM) -> "Normaliser":
        return cls(low=-torch.ones(dim), high=torch.ones(dim))

    def __call__(self, features: torch.Tensor) -> torch.Tensor:
        low, high = self.low.to(features), self.high.to(features)
        return 2 * (features - low) / (high - low) - 1

    def state_dict(self) -> dict:
        return {"low": self.low.clone(), "high": self.high.clone()}

    @classmethod
    def from_state_dict(cls, state: dict) -> "Normaliser":
        return cls(low=state["low"], high=state["high"])
