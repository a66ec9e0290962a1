"""The whole-recording fast path (``OnlinePhaseEstimator.estimate``, ``estimate_recording``)
gives the phases of the streaming step, sample by sample: 1e-5 rad, NaN at the same places."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import oscillation, served_with, untrained

from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.online import OnlinePhaseEstimator, _on_input_times, _resample
from phase_rl.serving.recording import estimate_recording
from phase_rl.serving.step import estimate_offline

SHIPPED = TrainedEstimator.load()
TOLERANCE = 1e-5  # rad


def markers(seconds: float, rate: float = 100.0) -> np.ndarray:
    """Three moving markers, a near-still one (0.5 mm against 1 mm of noise) and one whose centre
    drifts along its axis (by 50 mm, a 20 s period), ``[T, 5, 3]`` (other frequencies, amplitudes
    and axes), with gaps: a short one, one longer than the whole cycle's CYCLE_GAP_S, one sample,
    one at the end."""
    drift_axis = np.array([0.6, 0.3, 0.74]) / np.linalg.norm([0.6, 0.3, 0.74])
    drifting = oscillation(seconds, rate, frequency=1.2, amplitude=0.1, seed=5)
    drifting += 0.05 * np.sin(2 * np.pi * 0.05 * np.arange(len(drifting)) / rate)[:, None] * drift_axis
    positions = np.stack([
        oscillation(seconds, rate, frequency=0.8, seed=1),
        oscillation(seconds, rate, frequency=1.3, amplitude=0.03, seed=2, axis=(0.1, 0.9, 0.2)),
        oscillation(seconds, rate, frequency=0.5, amplitude=0.25, seed=3, axis=(0.7, -0.7, 0.1)),
        oscillation(seconds, rate, frequency=0.7, amplitude=0.0005, seed=4, axis=(0.0, 0.2, 1.0)),  # near-still
        drifting,
    ], 1)
    at = lambda seconds: int(seconds * rate)
    positions[at(2.6): at(2.75), 0] = np.nan
    positions[at(3.0): at(3.6), 1] = np.nan
    positions[at(3.3), 2] = np.nan
    positions[at(seconds - 0.3):, 2, 1] = np.nan
    return positions


def stepped(online: OnlinePhaseEstimator, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Phases and measured flags ``[T, n]`` of ``OnlinePhaseEstimator.step``, sample by sample."""
    online.reset(positions.shape[1])
    phases, measured = [], []
    for sample in positions:
        phases.append(online.step(sample))
        measured.append(online.measured.numpy().copy())
    return np.stack(phases), np.stack(measured)


def assert_same_phases(fast: np.ndarray, reference: np.ndarray) -> None:
    np.testing.assert_array_equal(np.isnan(fast), np.isnan(reference))
    difference = np.abs(np.angle(np.exp(1j * (fast - reference.astype(np.float64)))))
    assert np.nanmax(difference) <= TOLERANCE, f"{np.nanmax(difference):.2e} rad"


@pytest.mark.parametrize("estimator, samples", [(SHIPPED, 200), (served_with(drift_gate=False), 200),
                                                (served_with(drift_gate=True), 200), (served_with(cycle_timing="turns"), 200),
                                                (served_with(cycle_timing="turns"), 3), (untrained(streaming=False), 20)],
                         ids=["shipped-buffer-200", "no-drift-gate-buffer-200", "drift-gate-buffer-200",
                              "turn-timing-buffer-200", "turn-timing-buffer-3", "window-network-buffer-20"])
def test_estimate_equals_the_streaming_step(estimator, samples):
    """Several markers at once, through gaps, after a long buffer and after a short one (whose
    first-cycle options the fast path runs through the step itself)."""
    positions = markers(seconds=4.0)
    online = OnlinePhaseEstimator(estimator, calibration_samples=samples, backend="torch")
    reference, reference_measured = stepped(online, positions)
    fast = online.estimate(positions)
    assert fast.shape == positions.shape[:2] and np.isfinite(fast[online.warmup:]).all()
    assert_same_phases(fast, reference)
    np.testing.assert_array_equal(online.measured, reference_measured)
    assert not online.measured[np.isnan(positions).any(-1)].any()
    single = online.estimate(positions[:, 1])  # one marker, [T, 3]
    assert single.shape == (len(positions),)
    assert_same_phases(single, reference[:, 1])


def test_the_drift_gate_acts_on_the_drifting_marker():
    """The drifting marker of ``markers`` opens the gate: its phases change with it."""
    positions = markers(seconds=20.0)[:, 4]
    gated, plain = (OnlinePhaseEstimator(served_with(drift_gate=on), calibration_samples=200, backend="torch").estimate(positions)
                    for on in (True, False))
    assert np.nanmean(np.abs(np.angle(np.exp(1j * (gated - plain))))) > 0.05  # 0.11 rad on average


def test_estimate_of_another_rate_is_the_step_at_the_model_rate_mapped_back():
    positions = markers(seconds=4.0, rate=250.0)[:, :2]
    online = OnlinePhaseEstimator(SHIPPED, calibration_samples=150, backend="torch")
    reference, measured = stepped(online, _resample(positions, 250.0, 100.0))
    reference, measured = _on_input_times(reference.astype(np.float64), measured, 100.0, 250.0, len(positions))
    fast = online.estimate(positions, rate=250.0)
    assert fast.shape == (len(positions), 2)
    assert_same_phases(fast, reference)
    np.testing.assert_array_equal(online.measured, measured)


def test_whole_recording_calibration_equals_the_offline_step():
    """``calibration_samples=None`` (no buffer, no hand-over: the plain running statistics)."""
    positions = torch.from_numpy(markers(seconds=4.0)).transpose(0, 1)
    reference, reference_measured = estimate_offline(SHIPPED, positions, None)
    fast, measured = estimate_recording(SHIPPED, positions, None)
    assert_same_phases(fast.numpy(), reference.numpy())
    assert torch.equal(measured, reference_measured)


@pytest.mark.slow
@pytest.mark.parametrize("samples", [200, 3])
@pytest.mark.parametrize("features", [{"drift_gate": False}, {"drift_gate": True}, {"cycle_timing": "turns"}],
                         ids=["no-drift-gate", "drift-gate", "turn-timing"])
def test_a_long_recording_equals_the_streaming_step(samples, features):
    """45 s: the hand-over ends (20 s of evidence) and the running statistics go on alone, or,
    with the drift gate, the whole cycles are timed to the end."""
    positions = markers(seconds=45.0)
    online = OnlinePhaseEstimator(served_with(**features), calibration_samples=samples, backend="torch")
    reference, reference_measured = stepped(online, positions)
    assert_same_phases(online.estimate(positions), reference)
    np.testing.assert_array_equal(online.measured, reference_measured)
