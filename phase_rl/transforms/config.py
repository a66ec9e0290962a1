"""Config schema of the transforms group: the chain between the env and the agent."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class MotionConfig:
    reference: str = "test:0"  # a recording path, or "<split>:<index>" of the dataset
    noise: float = 0.1  # the paper's sigma = 0.1, read in noise_unit (cm: 1 mm, mid-range of mocap noise)
    noise_unit: str = "cm"


@dataclass
class TransformsConfig:
    """Which phases the agent sees: ``phase`` (true) or ``phase_est`` (estimated from motion)."""

    name: str = "true_phase"
    phase_key: str = "phase"
    estimated: bool = False  # add MotionSynthesis -> CalibrationBuffer -> PhaseEstimator
    motion: MotionConfig = field(default_factory=MotionConfig)
    calibration_samples: int = 3
    checkpoint: str | None = None  # estimator checkpoint; None: the shipped one
