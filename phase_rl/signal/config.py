"""The feature schema (``model.features``), without torch: the config schemas load before it."""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from phase_rl.errors import PhaseRLError


class Scale(StrEnum):
    """``none``: the paper's raw calibrated position and velocity; ``adaptive``: phase_rl's
    running-frame, amplitude-normalised features (phase_rl.signal.features)."""

    none = "none"
    adaptive = "adaptive"


SCALES = tuple(scale.value for scale in Scale)


class CycleTiming(StrEnum):
    """How the whole cycles are timed (phase_rl.signal.features): ``crossings`` of a level
    around the centre, or ``turns`` (back from the extreme since the last turn)."""

    crossings = "crossings"
    turns = "turns"


CYCLE_TIMINGS = tuple(timing.value for timing in CycleTiming)


@dataclass
class FeatureConfig:
    """How positions become features (saved with every checkpoint). Defaults: the shipped
    estimator's (phase_rl/checkpoints/estimator.pt, ``model=lstm``); the paper's are in
    ``conf/model/paper.yaml``."""

    scale: Scale = Scale.adaptive
    time_constant_s: float = 3.0
    running_axis: bool = True
    prior_amplitude_m: float = 0.1
    prior_frequency_hz: float = 0.7
    # after a buffer shorter than this, the centre starts from the mean over the last whole cycle;
    # None: the running mean from the start, as a checkpoint saved before it existed was trained
    # (docs/decisions/022-whole-cycle-handover.md)
    handover_s: float | None = 20.0
    # after a buffer shorter than HALF_CYCLE_BUFFER_S, before the first whole cycle, once both turning
    # points have been seen: the mean and RMS amplitude of the half cycle between them instead of
    # the running ones (docs/decisions/033-half-cycle-centre.md)
    half_cycle_centre: bool = True
    # after a buffer of at most MIN_EVIDENCE samples, until the second turning point: the features'
    # position around the centre of a harmonic oscillation fitted to the samples since the start
    # (docs/decisions/034-harmonic-fit.md)
    harmonic_centre: bool = True
    # after a buffer of l samples, the running mean squares of the position and the velocity start
    # from the buffer's own, not the priors' (weighted in from MIN_EVIDENCE to BUFFER_STATISTICS_S)
    # (docs/decisions/051-buffer-statistics-protocol.md)
    buffer_statistics: bool = True
    # after a buffer, once a whole cycle has been timed: the features are taken around its mean, not the
    # running mean, wherever the running mean lags it by DRIFT_GATE_LAG amplitudes (a drifting centre),
    # for the whole stream (docs/decisions/058-drift-gate-protocol.md)
    drift_gate: bool = True
    # how the whole cycles are timed: "crossings" of +-CYCLE_LEVEL amplitudes around the centre, or "turns",
    # once back TURN_LEVEL amplitudes from the extreme since the last turn, which need no centre
    # (docs/decisions/060-turn-timing-protocol.md)
    cycle_timing: CycleTiming = CycleTiming.turns

    def __post_init__(self) -> None:
        if self.scale not in SCALES:
            raise PhaseRLError(f"model.features.scale: must be one of {SCALES}, got {self.scale!r}")
        self.scale = Scale(self.scale).value  # a plain str, as checkpoints save it
        if self.cycle_timing not in CYCLE_TIMINGS:
            raise PhaseRLError(f"model.features.cycle_timing: must be one of {CYCLE_TIMINGS}, got {self.cycle_timing!r}")
        self.cycle_timing = CycleTiming(self.cycle_timing).value
        if self.handover_s is not None and not 0 < self.handover_s < math.inf:
            raise PhaseRLError(f"model.features.handover_s: must be a finite number of seconds > 0, or null, "
                               f"got {self.handover_s!r}")
        if self.half_cycle_centre and self.handover_s is None:
            raise PhaseRLError("model.features.half_cycle_centre: needs handover_s (the turning points are "
                               "timed with the whole-cycle centre), got handover_s=null")
        if self.drift_gate and self.handover_s is None:
            raise PhaseRLError("model.features.drift_gate: needs handover_s (it gates the whole-cycle centre), "
                               "got handover_s=null")
        if self.harmonic_centre and not self.half_cycle_centre:
            raise PhaseRLError("model.features.harmonic_centre: needs half_cycle_centre (it ends at the second "
                               "turning point), got half_cycle_centre=false")
