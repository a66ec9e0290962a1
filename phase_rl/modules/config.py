"""Config schema of the estimator network (the model group)."""

from __future__ import annotations

from dataclasses import dataclass, field

from phase_rl.signal.config import FeatureConfig


@dataclass
class EstimatorConfig:
    """The LSTM phase estimator. Defaults: the paper's network (w = 10, 128 units, dropout 0.2)."""

    window: int = 10
    hidden_size: int = 128
    num_layers: int = 1
    dropout: float = 0.2
    streaming: bool = False  # carry the LSTM state sample to sample instead of re-reading a window
    features: FeatureConfig = field(default_factory=FeatureConfig)
