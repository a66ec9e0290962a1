"""Tests of the classical online phase estimators (phase_rl.signal.baselines).

Accuracy bounds are stated per method on a clean sinusoid whose frequency drifts by +-20 %
(0.3-1.2 Hz, 100 Hz, 40 s, error averaged from 3 s on); measured values (4 seeds, worst):
phase portrait 0.054 rad (0.015 without smoothing), ecHT 0.043 rad, AFO 0.097 rad.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
import torch

from phase_rl.signal.baselines import (
    BASELINES,
    adaptive_oscillator,
    echt,
    echt_kernel,
    estimate_baseline,
    phase_portrait,
)
from phase_rl.signal.portrait_stream import PhasePortraitStream

torch.set_num_threads(1)

RATE = 100.0

METHODS = {
    "phase_portrait": (phase_portrait, {}),
    "phase_portrait_unsmoothed": (phase_portrait, {"smoothing_hz": None}),
    "echt": (echt, {}),
    "afo": (adaptive_oscillator, {}),
}
# Mean circular error (rad) from 3 s on, clean sinusoid with drifting frequency (module doc).
BOUNDS = {"phase_portrait": 0.08, "phase_portrait_unsmoothed": 0.03, "echt": 0.07, "afo": 0.13}


def drifting_sinusoids(seed: int, rows: int = 6, samples: int = 4000, noise: float = 0.0):
    """x = A cos(theta), theta' = 2 pi f0 (1 + 0.2 sin(2 pi t / P + c)); returns (x [N, T], theta [N, T])."""
    rng = np.random.default_rng(seed)
    t = np.arange(samples) / RATE
    xs, thetas = [], []
    for _ in range(rows):
        f0 = rng.uniform(0.3, 1.2)
        f = f0 * (1 + 0.2 * np.sin(2 * np.pi * t / rng.uniform(15, 30) + rng.uniform(0, 2 * np.pi)))
        theta = 2 * np.pi * np.cumsum(f) / RATE + rng.uniform(-np.pi, np.pi)
        xs.append(rng.uniform(0.05, 0.3) * np.cos(theta) + noise * rng.normal(size=samples))
        thetas.append(theta)
    return np.stack(xs), np.stack(thetas)


def error(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (estimate - truth))))


def assert_same(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> None:
    """Equal up to ``atol`` on the circle, with NaN in the same places."""
    assert np.array_equal(np.isnan(a), np.isnan(b))
    both = ~np.isnan(a)
    assert np.all(error(a[both], b[both]) <= atol)


@pytest.mark.parametrize("name", list(METHODS))
@pytest.mark.parametrize("seed", [0, 1])
def test_clean_drifting_sinusoid(name, seed):
    fn, kwargs = METHODS[name]
    x, theta = drifting_sinusoids(seed)
    phases = fn(x, RATE, **kwargs)
    assert phases.shape == x.shape
    e = error(phases, theta)[:, 300:]
    assert np.isfinite(e).all()
    assert e.mean() < BOUNDS[name], f"{name}: mean error {e.mean():.4f}"
    # The convention: theta = 0 at the maximum of x, increasing; -x is half a turn away.
    flipped = fn(-x, RATE, **kwargs)
    assert error(flipped, theta + math.pi)[:, 300:].mean() < BOUNDS[name]


@pytest.mark.parametrize("name", list(METHODS))
@pytest.mark.parametrize("frequency", [0.25, 0.6, 1.5])
def test_constant_frequency_cosine(name, frequency):
    fn, kwargs = METHODS[name]
    t = np.arange(4000) / RATE
    theta = 2 * np.pi * frequency * t + 0.4
    phases = fn(0.1 * np.cos(theta)[None] + 0.02, RATE, **kwargs)  # an offset the centre must remove
    assert error(phases, theta)[:, 500:].mean() < 0.1


@pytest.mark.parametrize("name", list(METHODS))
def test_causal(name):
    """Changing samples from t0 on leaves every output before t0 unchanged."""
    fn, kwargs = METHODS[name]
    x, _ = drifting_sinusoids(3, rows=3, samples=2500, noise=0.001)
    x[0, 800:840] = np.nan
    x[1, 1200:1210] = np.nan
    reference = fn(x, RATE, **kwargs)
    rng = np.random.default_rng(0)
    for t0 in (500, 820, 841, 1205, 2000):
        changed = x.copy()
        changed[:, t0:] = rng.normal(0.0, 0.5, size=changed[:, t0:].shape)
        changed[2, t0 + 3 : t0 + 40] = np.nan
        assert_same(fn(changed, RATE, **kwargs)[:, :t0], reference[:, :t0])


@pytest.mark.parametrize("name", list(METHODS))
def test_gap_extrapolation_and_recovery(name):
    """During a gap the phase advances linearly at the last frequency estimate; afterwards the
    estimate recovers: 2-4 s after a 0.5 s gap it is back to within 0.05 rad of its no-gap error."""
    fn, kwargs = METHODS[name]
    x, theta = drifting_sinusoids(0)
    gap = slice(2000, 2050)
    occluded = x.copy()
    occluded[:, gap] = np.nan
    phases = fn(occluded, RATE, **kwargs)
    inside = phases[:, gap]
    assert np.isfinite(inside).all()
    steps = np.angle(np.exp(1j * np.diff(phases[:, 1999:2050], axis=-1)))
    np.testing.assert_allclose(steps, steps[:, :1].repeat(steps.shape[1], 1), atol=1e-9)
    assert (steps > 0).all() and (steps < 2 * np.pi * 3 / RATE).all()  # a plausible frequency
    # Extrapolation error stays moderate over 0.5 s.
    assert error(inside, theta[:, gap]).mean() < 0.3
    before = fn(x, RATE, **kwargs)
    after = slice(2250, 2450)
    assert error(phases[:, after], theta[:, after]).mean() < error(before[:, after], theta[:, after]).mean() + 0.05
    # Outputs before the gap do not know about it.
    assert_same(phases[:, :2000], before[:, :2000])


@pytest.mark.parametrize("name", list(METHODS))
def test_warm_up_leading_nan_and_empty_rows(name):
    fn, kwargs = METHODS[name]
    x, _ = drifting_sinusoids(1, rows=3, samples=1500)
    x[1, :150] = np.nan  # first seen sample: 150
    x[2] = np.nan  # never seen
    phases = fn(x, RATE, **kwargs)
    warm = int(2.0 * RATE)
    assert np.isnan(phases[0, :warm]).all() and np.isfinite(phases[0, warm:]).all()
    assert np.isnan(phases[1, : 150 + warm]).all() and np.isfinite(phases[1, 150 + warm :]).all()
    assert np.isnan(phases[2]).all()
    assert np.all((phases[np.isfinite(phases)] > -math.pi) & (phases[np.isfinite(phases)] <= math.pi))


@pytest.mark.parametrize("name", list(METHODS))
def test_rows_are_independent(name):
    fn, kwargs = METHODS[name]
    x, _ = drifting_sinusoids(2, rows=4, samples=1500, noise=0.002)
    x[2, 700:760] = np.nan
    batch = fn(x, RATE, **kwargs)
    for i in range(len(x)):
        assert_same(batch[i], fn(x[i], RATE, **kwargs))


@pytest.mark.parametrize("name", list(METHODS))
def test_array_kinds(name):
    fn, kwargs = METHODS[name]
    x, _ = drifting_sinusoids(0, rows=2, samples=600)
    as_numpy = fn(x, RATE, **kwargs)
    assert isinstance(as_numpy, np.ndarray) and as_numpy.shape == (2, 600)
    as_torch = fn(torch.from_numpy(x).float(), RATE, **kwargs)
    assert isinstance(as_torch, torch.Tensor) and as_torch.dtype == torch.float32 and as_torch.shape == (2, 600)
    single = fn(x[0], RATE, **kwargs)
    assert single.shape == (600,)
    assert_same(single, as_numpy[0])
    with pytest.raises(ValueError):
        fn(x[None], RATE, **kwargs)


def test_registry_and_estimate_baseline():
    assert set(BASELINES) == {"phase_portrait", "echt", "afo"}
    x, _ = drifting_sinusoids(1, rows=2, samples=800)
    positions = torch.from_numpy(np.stack([x, 0.3 * x[::-1], np.zeros_like(x)], -1))  # [N, T, 3]
    for name, fn in BASELINES.items():
        phases = estimate_baseline(name, positions, RATE)
        assert isinstance(phases, torch.Tensor) and phases.shape == (2, 800)
        assert_same(phases.numpy(), fn(x, RATE))
    single = estimate_baseline("phase_portrait", positions[0].numpy(), RATE, smoothing_hz=None)
    assert_same(single, phase_portrait(x[0], RATE, smoothing_hz=None))
    with pytest.raises(ValueError, match="unknown baseline"):
        estimate_baseline("hilbert", positions, RATE)
    with pytest.raises(ValueError):
        estimate_baseline("echt", positions[..., :2], RATE)


@pytest.mark.parametrize("window", [64, 101, 250])
def test_echt_kernel_is_the_fft_procedure(window):
    """The FIR shortcut equals FFT -> positive frequencies -> band-pass response -> IFFT -> last sample."""
    rng = np.random.default_rng(window)
    band = (0.3, 2.0)
    segment = rng.normal(size=window)
    sos = scipy.signal.butter(2, band, btype="bandpass", fs=RATE, output="sos")
    spectrum = np.fft.fft(segment)
    frequencies = np.fft.fftfreq(window, d=1 / RATE)
    _, response = scipy.signal.sosfreqz(sos, worN=np.abs(frequencies), fs=RATE)
    weights = np.where(frequencies > 0, 2.0, 0.0)
    weights[0] = 1.0
    if window % 2 == 0:
        weights[window // 2] = 1.0
    explicit = np.fft.ifft(spectrum * weights * response)[-1]
    kernel = echt_kernel(window, RATE, band)
    shortcut = np.sum(kernel * segment[::-1])
    assert abs(explicit - shortcut) < 1e-10 * max(1.0, abs(explicit))


def test_documented_alternatives():
    """The tuning alternatives run; measured mean errors on this signal in the comments."""
    x, theta = drifting_sinusoids(0, rows=3)
    options = [
        (phase_portrait, {"amplitude": "range", "cycles": None, "smoothing_hz": None, "frequency_window_s": None}, 0.08),  # 0.050
        (phase_portrait, {"frequency_window_s": 2.0, "centre": False}, 0.10),  # 0.072
        # A fixed band's phase response is 0 only at its centre: biased across 0.3-1.2 Hz.
        (echt, {"band": (0.2, 2.0), "window_s": 3.0, "frequency_window_s": 2.0}, 0.6),  # 0.474
        (adaptive_oscillator, {"learning_rate": 0.1, "harmonics": 3, "cycles": None}, 0.16),  # 0.121
        (adaptive_oscillator, {"relative_gains": True, "coupling": 1.75, "frequency_gain": 0.2}, 0.14),  # 0.101
        (adaptive_oscillator, {"initial_frequency_hz": 0.7}, 0.16),  # single oscillator
    ]
    for fn, kwargs, bound in options:
        assert error(fn(x, RATE, **kwargs), theta)[:, 500:].mean() < bound, (fn.__name__, kwargs)
    with pytest.raises(ValueError):
        phase_portrait(x, RATE, amplitude="range")  # range needs fixed windows (cycles=None)
    with pytest.raises(ValueError):
        echt(x, RATE, band="narrow")
    with pytest.raises(ValueError):
        echt(x, RATE, passes=0)


# ---------------------------------------------------------------------------------------
# The streaming phase portrait equals the batch function.


def _test_signals(seed: int) -> np.ndarray:
    """Four rows of noisy oscillations of different frequency, amplitude and centre, each
    unmeasured for its first few samples (a calibration buffer filling)."""
    rng = np.random.default_rng(seed)
    t = np.arange(2500) / RATE
    rows = [a * np.cos(2 * np.pi * f * t * (1 + 0.1 * np.sin(0.2 * t)) + p) + c + 0.001 * rng.standard_normal(len(t))
            for f, p, a, c in [(0.5, 0.0, 1.0, 0.2), (1.2, 1.0, 0.1, 0.0), (0.3, 2.0, 0.05, -0.1), (0.9, 0.3, 0.3, 0.0)]]
    x = np.stack(rows)
    for row, leading in enumerate((0, 3, 50, 200)):
        x[row, :leading] = np.nan
    return x


@pytest.mark.parametrize("parameters", [
    {}, {"smoothing_hz": None}, {"cycles": None}, {"frequency_window_s": None},
    {"frequency_window_s": 1.0, "cycles": 1.0, "amplitude_window_s": 4.0}, {"centre": False, "smoothing_hz": 2.0},
])
def test_streaming_phase_portrait_equals_the_batch_function(parameters):
    x = _test_signals(0)
    reference = phase_portrait(x, RATE, **parameters)
    stream = PhasePortraitStream(len(x), RATE, **parameters)
    streamed = np.stack([stream.step(x[:, k]) for k in range(x.shape[1])], 1)
    assert (np.isnan(streamed) == np.isnan(reference)).all()
    both = np.isfinite(reference)
    assert np.abs(np.angle(np.exp(1j * (streamed[both] - reference[both])))).max() < 1e-9


def test_a_reset_row_of_the_streaming_phase_portrait_starts_again():
    x = _test_signals(1)
    stream = PhasePortraitStream(len(x), RATE)
    for k in range(700):
        stream.step(x[:, k])
    stream.reset(np.array([True, False, False, True]))
    later = x[:, 700:]
    streamed = np.stack([stream.step(later[:, k]) for k in range(later.shape[1])], 1)
    for row in (0, 3):  # as if the recording started at sample 700
        reference = phase_portrait(later[row], RATE)
        assert (np.isnan(streamed[row]) == np.isnan(reference)).all()
        both = np.isfinite(reference)
        assert np.abs(np.angle(np.exp(1j * (streamed[row, both] - reference[both])))).max() < 1e-6
    continued = phase_portrait(x[1], RATE)[700:]  # a row not reset goes on with its history
    assert np.nanmax(np.abs(np.angle(np.exp(1j * (streamed[1] - continued))))) < 1e-9
    with pytest.raises(ValueError, match="rms"):
        PhasePortraitStream(2, RATE, amplitude="range")
