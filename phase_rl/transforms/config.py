"""Config schema of the transforms group: the chain between the env and the agent."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class MotionConfig:
    reference: str = "test:0"  # a recording path, or "<split>:<index>" of the dataset
    noise: float = 0.1  # the paper's sigma = 0.1, in the unit of its Vicon data (mm)
    noise_unit: str = "mm"


@dataclass
class TransformsConfig:
    """Which phases the agent sees: ``phase`` (true) or ``phase_est`` (estimated from motion)."""

    name: str = "true_phase"
    phase_key: str = "phase"
    estimated: bool = False  # add MotionSynthesis -> CalibrationBuffer -> PhaseEstimator
    motion: MotionConfig = field(default_factory=MotionConfig)
    calibration_samples: int = 3
    checkpoint: str | None = None  # estimator checkpoint; None: the shipped one
    backend: str = "torch"  # how PhaseEstimator runs the step: torch, compile or onnxruntime (docs/export.md)
    # estimated chains: the agent's frequency is held until every oscillator has an estimate
    # (phase_rl/transforms/hold.py); false: it acts on the placeholder 0 of the warm-up
    hold_until_observed: bool = True
