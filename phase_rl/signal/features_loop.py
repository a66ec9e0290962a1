"""The feature step of :mod:`phase_rl.signal.features` as a plain-Python loop over one trajectory.

The fast path for whole recordings (:func:`phase_rl.serving.recording.estimate_recording`):
:func:`feature_step` spends ~3 ms of tensor-op dispatch per sample on a handful of numbers;
this loop does the same arithmetic on Python floats, ~100x faster. It is a second
implementation of the step, so tests/test_estimate_fast.py proves that the phases agree with
the streaming step's sample by sample. It covers the part of the step that acts after the
first whole cycle: the running centre (with the whole-cycle hand-over), the running
covariance and axis, the RMS amplitudes. The first-cycle options (``half_cycle_centre``,
``harmonic_centre``), which act only after a buffer under ``HALF_CYCLE_BUFFER_S`` and until
the first whole cycle, run through :func:`feature_step` itself for those samples
(:func:`_reference_prefix`), and the loop takes over from its state.

The loop and the step both compute in float64 (``FEATURE_DTYPE`` of
:mod:`phase_rl.serving.step`), in another order of operations, so the features differ by
float64 rounding; the discrete decisions (the half cycles' crossings) can only differ where a
value ties with its threshold to that precision.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from phase_rl.signal.config import FeatureConfig
from phase_rl.signal.features import (
    CYCLE_GAP_S,
    CYCLE_LEVEL,
    DRIFT_GATE_BALANCE,
    DRIFT_GATE_LAG,
    FEATURE_DIM,
    HALF_CYCLE_BUFFER_S,
    HARMONIC_BUFFER_S,
    TURN_LEVEL,
    UNCALIBRATED_EVIDENCE,
    FeatureState,
    feature_step,
    whole_cycle_evidence,
)

_FIELDS = ("last_position", "gap", "frame", "centre", "centre2", "covariance", "axis", "mean_square",
           "velocity_square", "evidence", "half", "last_half", "cycle", "side", "since_turn", "drift_gate")


def features_of_trajectory(positions: np.ndarray, state: FeatureState, rate: float,
                           config: FeatureConfig) -> tuple[np.ndarray, np.ndarray]:
    """Features ``[T, 6]`` (float32, NaN where not valid) and validity ``[T]`` of one
    trajectory's calibrated ``positions [T, 3]`` from ``state`` (batch shape ``()``), as
    :func:`features_offline` gives them."""
    positions = np.asarray(positions, dtype=np.float64)
    features = np.full((len(positions), FEATURE_DIM), np.nan, dtype=np.float32)
    valid = np.zeros(len(positions), dtype=bool)
    start, state = _reference_prefix(positions, state, rate, config, features, valid)
    if start < len(positions):
        _Loop(state, rate, config).run(positions[start:], features[start:], valid[start:])
    return features, valid


def _first_cycle_options_act(state: FeatureState, rate: float, config: FeatureConfig) -> bool:
    """Whether the first-cycle options can still act: after a short buffer (``state.evidence``
    before the first sample), until the first whole cycle (``cycle[3]``), in the hand-over."""
    if config.scale == "none" or config.handover_s is None or float(state.cycle[3]) > 0:
        return False
    buffer = float(state.evidence)
    if buffer >= config.handover_s * rate:
        return False
    return bool((config.half_cycle_centre and buffer < HALF_CYCLE_BUFFER_S * rate)
                or (config.harmonic_centre and buffer < HARMONIC_BUFFER_S * rate))


def _reference_prefix(positions: np.ndarray, state: FeatureState, rate: float, config: FeatureConfig,
                      features: np.ndarray, valid: np.ndarray) -> tuple[int, FeatureState]:
    """Run :func:`feature_step` itself while the first-cycle options can act, writing into
    ``features`` and ``valid``; returns the first sample it did not run and the state there.
    (Once ``cycle[3]`` is set their weights are 0 for good.)"""
    if not _first_cycle_options_act(state, rate, config):
        return 0, state
    samples = torch.from_numpy(positions)
    for t in range(len(positions)):
        if float(state.cycle[3]) > 0:
            return t, state
        f, v, state = feature_step(state, samples[t], rate, config)
        features[t], valid[t] = f.numpy(), bool(v)
    return len(positions), state


def _vector(tensor: torch.Tensor):
    values = tensor.double().tolist()
    return values if isinstance(values, list) else float(values)


class _Loop:
    """The running statistics of one trajectory as Python floats (3-vectors as lists)."""

    def __init__(self, state: FeatureState, rate: float, config: FeatureConfig):
        for name in _FIELDS:
            setattr(self, name, _vector(getattr(state, name)))
        self.gap = int(self.gap)
        self.rate, self.config = rate, config
        self.exponential = 1.0 - math.exp(-1.0 / (config.time_constant_s * rate))
        self.handover = None if config.handover_s is None else config.handover_s * rate
        self.cycles_until = whole_cycle_evidence(config, rate)

    def run(self, positions: np.ndarray, features: np.ndarray, valid: np.ndarray) -> None:
        """Advance over ``positions [T, 3]``, writing ``features [T, 6]`` and ``valid [T]``."""
        seen_all = np.isfinite(positions).all(-1).tolist()
        adaptive = self.config.scale != "none"
        for t, (position, seen) in enumerate(zip(positions.tolist(), seen_all)):
            velocity, is_valid = self._advance(position, seen)
            if not (adaptive or is_valid):
                continue
            feature = self._adaptive(position if seen else None, velocity, is_valid) if adaptive else position + velocity
            if is_valid:
                features[t] = feature
                valid[t] = True

    def _advance(self, position: list, seen: bool) -> tuple[list, bool]:
        """The velocity from the last valid sample, whether it exists; last position and gap advanced."""
        has_previous = self.gap > 0
        velocity = None
        self._previous_gap, self._previous_position = self.gap, self.last_position
        if seen:
            scale = self.rate / max(self.gap, 1)
            velocity = [(p - q) * scale for p, q in zip(position, self.last_position)]
            self.last_position = position
        self.gap = 1 if seen else (self.gap + 1 if has_previous else self.gap)
        return velocity, seen and has_previous

    def _adaptive(self, position: list | None, velocity: list | None, valid: bool) -> list | None:
        """The adaptive features of the sample (``position`` None: unseen), the statistics updated."""
        seen = position is not None
        evidence = self.evidence + (1.0 if seen else 0.0)
        alpha = max(1.0 / evidence, self.exponential)
        alpha2 = min(max(2.0 / evidence, self.exponential), 1.0)
        seen_w = alpha if seen else 0.0
        safe = position if seen else self.centre
        centre = [c + seen_w * (s - c) for c, s in zip(self.centre, safe)]
        w2 = alpha2 if seen else 0.0
        centre2 = [c2 + w2 * (c - c2) for c, c2 in zip(centre, self.centre2)]
        if self.evidence < self.cycles_until:
            self._whole_cycle(safe, seen)
        self.centre, self.centre2, self.evidence = centre, centre2, evidence
        running = self._running_centre()
        offset = [s - r for s, r in zip(safe, running)]
        self.mean_square += seen_w * (_dot(offset, offset) - self.mean_square)
        speed2 = _dot(velocity, velocity) if velocity is not None else 0.0
        self.velocity_square += (alpha if valid else 0.0) * (speed2 - self.velocity_square)
        if self.config.running_axis:
            to_running = self._running_frame(offset, seen_w)
        if not valid:
            return None
        if self.config.running_axis:
            offset, velocity = _apply(to_running, offset), _apply(to_running, velocity)
        amplitude = math.sqrt(2 * self.mean_square)
        velocity_amplitude = math.sqrt(2 * self.velocity_square)
        return [o / amplitude for o in offset] + [v / velocity_amplitude for v in velocity]

    def _running_centre(self) -> list:
        """:func:`running_centre` (its half-cycle term is 0 here)."""
        if self.handover is None:
            return self.centre2
        weight = max(1.0 - self.evidence / self.handover, self.drift_gate if self.config.drift_gate else 0.0, 0.0)
        weight *= (self.evidence < UNCALIBRATED_EVIDENCE) * self.cycle[3]
        return [b + weight * (c - b) for b, c in zip(self.centre2, self.cycle[:3])]

    def _whole_cycle(self, position: list, seen: bool) -> None:
        """:func:`_whole_cycle`'s update from the statistics before the sample (``position``: safe)."""
        here = position + [1.0] if seen else [0.0, 0.0, 0.0, 0.0]
        missing = max(self._previous_gap - 1, 0) if seen else 0
        kept = missing <= CYCLE_GAP_S * self.rate
        if kept:
            open_ = 1.0 if self.half[3] > 0 else 0.0
            half = [h + open_ * missing * (q + e) / 2 for h, q, e in zip(self.half, self._previous_position + [1.0], here)]
            last_half = self.last_half
        else:
            half, last_half = [0.0] * 4, [0.0] * 4
        if self.config.cycle_timing == "turns":
            side = self._turned(position) if seen else self.side
        else:
            along = _dot([p - c for p, c in zip(position, self._running_centre())], self.axis)
            level = CYCLE_LEVEL * math.sqrt(2 * self.mean_square)
            side = (1.0 if along > level else -1.0 if along < -level else self.side) if seen else self.side
        crossing = side != self.side and self.side != 0
        if crossing and half[3] > 0 and last_half[3] > 0:
            whole = [a + b for a, b in zip(last_half, half)]
            self.cycle = [w / max(whole[3], 1.0) for w in whole[:3]] + [1.0]
            if self.config.drift_gate:
                self.drift_gate = self._drift_gate(half[3], last_half[3])
        self.side = side
        if crossing:
            self.last_half, self.half = half, here
        else:
            open_ = 1.0 if half[3] > 0 else 0.0
            self.last_half, self.half = last_half, [h + open_ * e for h, e in zip(half, here)]

    def _turned(self, position: list) -> float:
        """:func:`_turned`'s side after the seen ``position``, ``since_turn`` updated."""
        along = _dot(position, self.axis)
        level = TURN_LEVEL * math.sqrt(2 * self.mean_square)
        first = self._previous_gap == 0
        high = along if first else max(self.since_turn[0], along)
        low = along if first else min(self.since_turn[1], along)
        side = self.side
        if self.side >= 0 and along < high - level:
            side, high, low = -1.0, along, along
        elif self.side <= 0 and along > low + level:
            side, high, low = 1.0, along, along
        self.since_turn = [high, low]
        return side

    def _drift_gate(self, half: float, last_half: float) -> float:
        """:func:`drift_gate` at the whole cycle just timed (``self.cycle``)."""
        lag = abs(_dot([m - c for m, c in zip(self.cycle[:3], self.centre2)], self.axis)) / math.sqrt(2 * self.mean_square)
        low, high = DRIFT_GATE_LAG
        balanced = max(half, last_half) <= DRIFT_GATE_BALANCE * min(half, last_half)
        return min(max((lag - low) / (high - low), 0.0), 1.0) if balanced else 0.0

    def _running_frame(self, offset: list, seen_w: float) -> list:
        """The covariance and the axis updated (one power-iteration step, which keeps the axis'
        sign); returns the rotation onto the running axis."""
        cov = self.covariance
        self.covariance = [[cov[i][j] + seen_w * (offset[i] * offset[j] - cov[i][j]) for j in range(3)] for i in range(3)]
        axis = _apply(self.covariance, self.axis)
        norm = math.sqrt(_dot(axis, axis))
        self.axis = axis = [a / norm for a in axis]
        return _rotation_onto_x(axis)


def _dot(a: list, b: list) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _apply(matrix: list, vector: list) -> list:
    return [row[0] * vector[0] + row[1] * vector[1] + row[2] * vector[2] for row in matrix]


def _rotation_onto_x(direction: list, eps: float = 1e-8) -> list:
    """:func:`phase_rl.signal.calibration.rotation_onto_x` of one unit vector, written out."""
    norm = math.sqrt(_dot(direction, direction))
    x, y, z = (d / norm for d in direction)
    s2 = y * y + z * z
    if s2 < eps**2:
        if x > 0:
            return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        u = [y, -x, 0.0] if math.hypot(y, x) >= 1e-3 else [0.0, z, -y]
        n = math.sqrt(_dot(u, u))
        u = [c / n for c in u]
        return [[2 * u[i] * u[j] - (1.0 if i == j else 0.0) for j in range(3)] for i in range(3)]
    f = (1 - x) / max(s2, eps**2)
    return [[1 - s2 * f, y, z], [-y, 1 - y * y * f, -y * z * f], [-z, -y * z * f, 1 - z * z * f]]
