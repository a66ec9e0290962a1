"""Config schema of the transforms group: the chain between the env and the agent.

``chain`` is a list of ``_target_`` entries that ``phase_rl.factories.build_chain``
instantiates in order (phase_rl/conf/transforms/*.yaml); the other keys are the settings
the chain's builders read (the reference motion, the calibration buffer's length, the
estimator's checkpoint and backend).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any


class Backend(StrEnum):
    """How PhaseEstimator runs the streaming step (phase_rl.serving.backends.step_function)."""

    auto = "auto"
    torch = "torch"
    compile = "compile"
    onnxruntime = "onnxruntime"


class LengthUnit(StrEnum):
    m = "m"
    cm = "cm"
    mm = "mm"


class Waveform(StrEnum):
    ellipse = "ellipse"  # the paper's synthesis: (cos theta, sin theta) along the reference's axes
    strokes = "strokes"  # human-like: the synthetic generator's stroke shapes (phase_rl.data.synthetic.stroke_waveforms)


@dataclass
class MotionConfig:
    reference: str = "test:0"  # a recording path, or "<split>:<index>" of the dataset
    noise: float = 0.1  # the paper's sigma = 0.1, in the unit of its Vicon data (mm)
    noise_unit: LengthUnit = LengthUnit.mm
    waveform: Waveform = Waveform.ellipse
    stroke_seed: int = 20261223  # strokes: oscillator i moves like participant i of group 1 of the protocol at this seed


def true_phase_chain() -> list[Any]:
    """The shipped default chain (conf/transforms/true_phase.yaml): the observation of the true phases."""
    return [{"_target_": "phase_rl.factories.sync_observation", "phase_key": "phase"}]


@dataclass
class BaselineInLoopConfig:
    """The classical estimator of ``transforms=phase_portrait`` (phase_rl.transforms.baseline)."""

    name: str = "phase_portrait"  # a streaming baseline (phase_rl.transforms.baseline.STREAMING_BASELINES)
    parameters: dict[str, Any] = field(default_factory=dict)  # keyword arguments of the baseline (its tuned values)


@dataclass
class TransformsConfig:
    """Which phases the agent sees, as a chain of transforms (phase_rl/conf/transforms)."""

    name: str = "true_phase"
    chain: list[Any] = field(default_factory=true_phase_chain)
    motion: MotionConfig = field(default_factory=MotionConfig)
    calibration_samples: int = 3  # the CalibrationBuffer's l (the paper's closed loop: 3)
    checkpoint: str | None = None  # estimator checkpoint; None: the shipped one
    backend: Backend = Backend.torch
    baseline: BaselineInLoopConfig = field(default_factory=BaselineInLoopConfig)
