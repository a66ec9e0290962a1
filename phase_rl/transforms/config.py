"""Config schema of the transforms group: the chain between the env and the agent."""

from __future__ import annotations

from dataclasses import dataclass, field

from phase_rl.errors import PhaseRLError

AGENT_PHASES = ("estimated", "known")


def check_agent_phase(value: str) -> None:
    """``transforms.agent_phase`` is one of AGENT_PHASES (a one-line error otherwise)."""
    if value not in AGENT_PHASES:
        raise PhaseRLError(f"transforms.agent_phase: must be one of {list(AGENT_PHASES)}, got {value!r}")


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
    # estimated chains: the agent's own phase is "estimated" from its motion like the others'
    # (the paper's closed loop, the default) or "known", read from the env as a virtual agent
    # knows its own phase (docs/decisions.md, "The agent's own phase")
    agent_phase: str = "estimated"
    # std (rad) of Gaussian noise on the phases SyncObservation reads (PhaseNoise); the DQN's
    # training env takes it from trainer.dqn.phase_noise, every other env keeps 0
    phase_noise: float = 0.0

    def __post_init__(self) -> None:
        check_agent_phase(self.agent_phase)
        if self.phase_noise < 0:
            raise PhaseRLError(f"transforms.phase_noise: must be >= 0 rad, got {self.phase_noise!r}")
