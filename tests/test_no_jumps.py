"""No pi jumps (issue 29): after its first output the estimator never changes the orientation it
chose, so a controller fed its phase never sees the phase jump by more than the motion moves.

Random 3-D strokes: any direction (diagonals, where the labels' sign convention is a coin toss,
included), 20-450 mm peak to peak, 0.3-1.5 Hz, holds of 0-0.6 s at the turning points, a centre
drifting by 0-30 mm (times a standard normal 3-vector, a 20 s period), 0.5 mm of noise. The
latent phase is known, so the motion's own step is known: the output may not move by more than
1 rad beyond it between consecutive samples while the marker is measured.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from helpers import served_with
from scipy.stats import binomtest

from phase_rl.serving.online import OnlinePhaseEstimator
from phase_rl.signal.circular import excess_jumps

RATE = 100.0
JUMP = 1.0  # rad, beyond the motion's own step
ONLINE = OnlinePhaseEstimator.from_checkpoint(backend="torch")  # estimate(): the step's phases, all at once


def held_phase(seconds: float, frequency: float, hold_s: float) -> np.ndarray:
    """A latent phase ``[T]`` advancing at ``frequency`` that holds ``hold_s`` at each turning
    point (a multiple of pi)."""
    step, hold = 2 * math.pi * frequency / RATE, int(round(hold_s * RATE))
    phase, wait, turns, values = 0.0, hold, 0, []
    for _ in range(int(seconds * RATE)):
        values.append(phase)
        if wait > 0:
            wait -= 1
            continue
        turn = (turns + 1) * math.pi  # counted, not floor(phase / pi): 11 pi / pi rounds below 11
        if phase + step >= turn:
            phase, wait, turns = turn, hold, turns + 1
        else:
            phase += step
    return np.asarray(values)


def test_the_strokes_keep_moving():
    """The latent phase passes every turning point (it once stuck at the 11th, a rounding of
    floor(11 pi / pi) to 10), holding at each for the hold and no longer."""
    phase = held_phase(20.0, 1.0, 0.1)  # half cycles of 50 samples, holds of 10: 2000 / 60 of them
    assert phase[-1] >= 33 * math.pi
    still = np.flatnonzero(np.diff(phase) == 0)
    holds = np.split(still, np.flatnonzero(np.diff(still) > 1) + 1)
    assert len(holds) == 34 and all(len(hold) == 10 for hold in holds)


def stroke(direction, amplitude_pp: float, frequency: float, hold_s: float, drift_mm: float, seed: int):
    """Positions ``[T, 3]`` (metres) and the latent phase ``[T]`` of 20 s of strokes."""
    rng = np.random.default_rng(seed)
    phase = held_phase(20.0, frequency, hold_s)
    axis = np.asarray(direction) / np.linalg.norm(direction)
    other = np.cross(axis, rng.normal(size=3))
    other /= np.linalg.norm(other)
    t = np.arange(len(phase)) / RATE
    centre = np.array([0.3, -0.8, 1.1]) + 1e-3 * drift_mm * np.sin(2 * math.pi * 0.05 * t)[:, None] * rng.normal(size=3)
    along = amplitude_pp / 2 * np.cos(phase)
    positions = centre + along[:, None] * axis + 0.15 * amplitude_pp / 2 * np.sin(phase)[:, None] * other
    return positions + rng.normal(0, 5e-4, positions.shape), phase


def largest_excess_jump(positions: np.ndarray, latent: np.ndarray, online: OnlinePhaseEstimator = ONLINE) -> float:
    """The largest step of the estimate beyond the latent phase's step, over consecutive measured samples."""
    estimate = online.estimate(positions)
    both = online.measured[1:] & online.measured[:-1]
    assert both.sum() > len(positions) // 2, "the estimator measured most of the recording"
    jumps = np.abs(np.angle(np.exp(1j * np.diff(estimate))))
    motion = np.abs(np.diff(latent))
    largest = float((jumps - motion)[both].max())
    counted = excess_jumps(torch.from_numpy(estimate), torch.from_numpy(latent), torch.from_numpy(online.measured), JUMP)
    assert (int(counted) > 0) == (largest > JUMP)  # the report's count (phase_rl.signal.circular) agrees
    return largest


DIAGONALS = [(1, 1, 0), (1, -1, 0), (0, 1, -1), (1, 1, 1), (-1, 1, 1), (1, 0.98, 0.05)]


def stroke_census(count: int, seed: int) -> list[tuple]:
    """``count`` stroke parameters (direction, peak-to-peak amplitude in m, frequency in Hz, hold
    at the turning points in s, drift in mm, noise seed) from numpy's generator: half of the
    directions diagonals, the others uniform in the cube (none shorter than 0.2), the rest uniform
    in the ranges of the module's docstring."""
    rng = np.random.default_rng(seed)
    drawn = []
    for _ in range(count):
        direction = DIAGONALS[rng.integers(len(DIAGONALS))] if rng.random() < 0.5 else None
        while direction is None:
            candidate = tuple(rng.uniform(-1, 1, 3))
            direction = candidate if np.linalg.norm(candidate) > 0.2 else None
        drawn.append((direction, rng.uniform(0.02, 0.45), rng.uniform(0.3, 1.5), rng.uniform(0.0, 0.6),
                      rng.uniform(0.0, 30.0), int(rng.integers(10_001))))
    return drawn


def failing_strokes(count: int, seed: int) -> list[str]:
    """The strokes of ``stroke_census(count, seed)`` that fail the property, each with its step."""
    failing = []
    for parameters in stroke_census(count, seed):
        largest = largest_excess_jump(*stroke(*parameters))
        if largest > JUMP:
            failing.append(f"{parameters}: {largest:.3f} rad")
    return failing


# Fixed numpy draws (record 062), the same in every environment: Hypothesis' derandomized examples
# follow the constants of the code it has imported, so they changed with the code and the test
# selection. 7 of 1000 fresh strokes fail the property (record 061), nearly all finger-size or slow
# strokes whose centre drifts by their amplitude or more.
def test_no_jump_beyond_the_motion():
    assert failing_strokes(8, 29) == []


@pytest.mark.slow
def test_no_jump_beyond_the_motion_many_strokes():
    assert failing_strokes(80, 2929) == []


def test_a_long_hold_of_a_slow_small_stroke():
    """A counterexample a random search of the property found for the estimator fine-tuned on
    data=synthetic_wide alone (weights 415c887d32fafb98, not shipped: docs/decisions/050): 62 mm
    peak to peak on a diagonal at 0.31 Hz with 0.5 s holds, where its estimate ran from 1.7 to
    3.7 rad in 30 ms while the hand was still. The shipped estimator meets the property there."""
    positions, latent = stroke((1, -1, 0), 0.0625, 0.3125, 0.5, 12.0, 488)
    assert largest_excess_jump(positions, latent) <= JUMP


def test_a_small_fast_diagonal_stroke():
    """31 mm peak to peak along (1, 1, 0) at 1 Hz, no holds, no drift. With the running amplitudes
    started from the priors (0.1 m, 0.7 Hz) the network saw it at 0.16 of its scale, stalled for
    0.6 s after its first output and snapped onto it (a 1.37 rad step); started from the buffer's
    own (``model.features.buffer_statistics``, records 051-055) it tracks from the start."""
    positions, latent = stroke((1, 1, 0), 0.03125, 1.0, 0.0, 0.0, 0)
    assert largest_excess_jump(positions, latent) <= JUMP


@pytest.mark.parametrize("seed", [0, 1, 3])
def test_a_diagonal_stroke_after_a_short_buffer_keeps_its_orientation(seed):
    """The case of issue 29: two lab components of similar size, so the buffer and the running
    axis disagree on the labels' sign convention (the rule removed by record 044 flipped the
    output mid-stream here). After a 0.2 s buffer the output keeps its orientation: no jump
    once its first half second has passed, and never ~pi off the rest of the recording."""
    online = OnlinePhaseEstimator.from_checkpoint(calibration_samples=20, backend="torch")
    positions, latent = stroke((-0.8, 1.0, 0.2), 0.43, 0.5, 0.2, 20.0, seed)
    estimate = online.estimate(positions)
    settled = online.warmup + int(0.5 * RATE)
    jumps = np.abs(np.angle(np.exp(1j * np.diff(estimate[settled:])))) - np.abs(np.diff(latent[settled:]))
    assert jumps.max() <= JUMP
    offset = np.angle(np.exp(1j * (estimate[settled:] - latent[settled:])))
    assert np.abs(np.angle(np.exp(1j * (offset - np.median(offset))))).max() < 2.0


def streamed_with(**features) -> OnlinePhaseEstimator:
    """The shipped estimator, streamed after a 200-sample buffer, with these ``model.features`` options."""
    return OnlinePhaseEstimator(served_with(**features), calibration_samples=200, backend="torch")


def census_sign_test(change: OnlinePhaseEstimator, baseline: OnlinePhaseEstimator, seed: int,
                     alternative: str, count: int = 200) -> float:
    """Exact one-sided sign test on the strokes of ``stroke_census(count, seed)`` where ``change``
    and ``baseline`` disagree on the property (``alternative``: "greater", the change fails more;
    "less", fewer); prints the counts and returns p."""
    fails = {"change": [], "baseline": []}
    for parameters in stroke_census(count, seed):
        positions, latent = stroke(*parameters)
        fails["change"].append(largest_excess_jump(positions, latent, change) > JUMP)
        fails["baseline"].append(largest_excess_jump(positions, latent, baseline) > JUMP)
    on, off = np.asarray(fails["change"]), np.asarray(fails["baseline"])
    only_on, only_off = int((on & ~off).sum()), int((off & ~on).sum())
    p = binomtest(only_on, only_on + only_off, 0.5, alternative=alternative).pvalue if only_on + only_off else 1.0
    print(f"\nstrokes failing the property, of {count}: {int(on.sum())} with the change, {int(off.sum())} without; "
          f"{only_on} only with, {only_off} only without; sign test ({alternative}): p = {p:.2g}")
    return p


@pytest.mark.slow
def test_the_buffer_statistics_start_fails_no_more_strokes():
    """Record 054's guard (iii): on 200 fresh strokes, the running amplitudes started from the
    buffer's (``model.features.buffer_statistics``, record 051) do not fail the property on
    significantly more strokes than started from the priors."""
    assert census_sign_test(streamed_with(), streamed_with(buffer_statistics=False), 20270103, "greater") >= 0.05


@pytest.mark.slow
def test_the_drift_gate_fails_fewer_strokes():
    """Record 058's criterion (i): on 1000 fresh strokes, the drift gate on the whole-cycle centre
    (``model.features.drift_gate``) fails the property on significantly fewer strokes than the
    plain hand-over to the running mean (both with the cycles timed by crossings, as then)."""
    gated, plain = streamed_with(drift_gate=True, cycle_timing="crossings"), streamed_with(drift_gate=False, cycle_timing="crossings")
    assert census_sign_test(gated, plain, 20270303, "less", count=1000) < 0.05


@pytest.mark.slow
def test_the_turns_fail_fewer_strokes():
    """Record 060's criterion (i): on 1000 fresh strokes, whole cycles timed at the turns
    (``model.features.cycle_timing: turns``) fail the property on significantly fewer strokes
    than timed by crossings around the centre, with the drift gate on."""
    turns, crossings = streamed_with(cycle_timing="turns"), streamed_with(cycle_timing="crossings")
    assert census_sign_test(turns, crossings, 20270403, "less", count=1000) < 0.05
