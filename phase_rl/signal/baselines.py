"""Classical online phase estimators: the baselines the learned estimator must beat.

Every method here is **causal** (the phase at sample t uses samples <= t only), batched over
trajectories (``x [N, T]``; a loop over time at most, vectorised over N) and takes the
calibrated position projected on the calibrated axis — the x coordinate after
:meth:`phase_rl.signal.calibration.Calibration.apply` — and the sampling rate in Hz. The
phase convention is the labels' (:func:`phase_rl.signal.labels.phase_labels`): theta = 0 at a
maximum of x, increasing with time, wrapped to (-pi, pi].

* :func:`phase_portrait` — atan2 of the normalised velocity and position.
* :func:`echt` — the endpoint-corrected Hilbert transform (Schreglmann et al. 2021).
* :func:`adaptive_oscillator` — an adaptive-frequency phase oscillator (Righetti et al. 2006,
  Ronsse et al. 2011).

Shared behaviour (all three):

* **Warm-up.** The output is NaN for the first ``warmup_s`` seconds after the first seen
  sample (default 2 s, shorter than the 3 s that scoring skips, so every method is scored on
  the same samples as the learned estimator).
* **Gaps.** A NaN input sample yields the last phase extrapolated at the method's current
  frequency estimate, theta(t_last) + omega_hat(t_last) (t - t_last); NaN before the first
  estimate. (Same policy as the learned estimator.) The methods recover by themselves after
  the gap. Filters (phase portrait smoothing, ecHT) run over the gap filled by linear
  interpolation (:func:`phase_rl.signal.labels.fill_gaps`): a filled sample depends on the
  first sample after the gap, but it only enters outputs from that sample on, so causality
  holds; the velocity across a gap is the difference over the gap's duration, as in the
  features. The adaptive oscillator free-runs through a gap.
* **Inputs/outputs.** ``x`` is a numpy array or a torch tensor, ``[N, T]`` or ``[T]``; the
  phases come back in the same kind, shape and (floating) dtype. Computation is float64 numpy.

Tuning (docs/decisions/008-estimator-baselines.md) was done on the synthetic protocol's train + val split (144
trajectories, whole-trajectory calibration) against the offline labels, scored from 3 s
after the start to 1 s before the end; the defaults below are the tuned settings. Mean
circular error +- std over trajectories (train+val / test, rad): ecHT 0.088 +- 0.030 /
0.079 +- 0.024, phase portrait 0.097 +- 0.034 / 0.090 +- 0.024, AFO 0.105 +- 0.032 /
0.106 +- 0.033. Most of what remains is the waveform: the labels are the Hilbert phase of a
non-sinusoidal movement, which none of these models (noise-free data: 0.083 / 0.093 / 0.101).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.ndimage
import scipy.signal
import torch

from phase_rl.signal.circular import wrap
from phase_rl.signal.labels import fill_gaps

TWO_PI = 2.0 * math.pi


# ---------------------------------------------------------------------------------------
# Helpers (private): array handling, causal windows, gap extrapolation.


def _as_array(x) -> tuple[np.ndarray, Callable[[np.ndarray], object]]:
    """``x`` as float64 ``[N, T]`` and a function turning ``[N, T]`` phases back into x's kind and shape."""
    is_torch = isinstance(x, torch.Tensor)
    values = x.detach().cpu().double().numpy() if is_torch else np.asarray(x, dtype=np.float64)
    if values.ndim not in (1, 2):
        raise ValueError(f"baselines expect x of shape [N, T] or [T], got {list(values.shape)}")
    squeeze = values.ndim == 1
    values = np.atleast_2d(values)

    def restore(phases: np.ndarray):
        out = phases[0] if squeeze else phases
        if is_torch:
            dtype = x.dtype if x.is_floating_point() else torch.float64
            return torch.from_numpy(np.ascontiguousarray(out)).to(dtype=dtype, device=x.device)
        return out

    return values, restore


def _wrap(phase: np.ndarray) -> np.ndarray:
    """To (-pi, pi] with the project's :func:`phase_rl.signal.circular.wrap` (NaN kept)."""
    return wrap(torch.from_numpy(np.ascontiguousarray(phase, dtype=np.float64))).numpy()


def _samples(seconds: float, rate: float) -> int:
    return max(int(round(seconds * rate)), 1)


def _window_sum(values: np.ndarray, window) -> np.ndarray:
    """Causal moving sum of ``values [N, T]`` over the last ``window`` samples (fewer at the start).

    ``window`` is an int or an ``[N, T]`` array of per-sample window lengths.
    """
    total = np.concatenate([np.zeros_like(values[:, :1]), np.cumsum(values, axis=-1)], axis=-1)
    end = np.arange(1, values.shape[-1] + 1)[None, :]
    start = np.maximum(end - np.asarray(window), 0)
    rows = np.arange(values.shape[0])[:, None]
    return total[rows, np.broadcast_to(end, values.shape)] - total[rows, start]


def _window_max(values: np.ndarray, window: int) -> np.ndarray:
    """Causal moving maximum over the last ``window`` samples (-inf entries never win)."""
    return scipy.ndimage.maximum_filter1d(values, size=window, axis=-1, origin=(window - 1) // 2, mode="nearest")


def _running_stats(
    values: np.ndarray, seen: np.ndarray, window: int, method: str
) -> tuple[np.ndarray, np.ndarray]:
    """Causal running centre and amplitude of ``values [N, T]`` over the past ``window`` samples.

    ``window``: an int, or (``"rms"`` only) an ``[N, T]`` array of per-sample lengths.

    ``"rms"``: centre = mean, amplitude = sqrt(2) * standard deviation (a sinusoid's amplitude).
    ``"range"``: centre = mid-range, amplitude = half the range (max-abs about the mid-range).
    Unseen samples are left out; before the first seen sample the result is NaN.
    """
    if method == "rms":
        w = seen.astype(np.float64)
        v = np.where(seen, values, 0.0)
        count = _window_sum(w, window)
        mean = _window_sum(v, window) / np.where(count > 0, count, np.nan)
        mean_square = _window_sum(v * v, window) / np.where(count > 0, count, np.nan)
        amplitude = np.sqrt(2.0 * np.maximum(mean_square - mean * mean, 0.0))
        return mean, amplitude
    if method == "range":
        if not np.isscalar(window):
            raise ValueError("amplitude='range' needs a fixed window (cycles=None)")
        high = _window_max(np.where(seen, values, -np.inf), window)
        low = -_window_max(np.where(seen, -values, -np.inf), window)
        ok = np.isfinite(high) & np.isfinite(low)
        high, low = np.where(ok, high, np.nan), np.where(ok, low, np.nan)
        return 0.5 * (high + low), 0.5 * (high - low)
    raise ValueError(f"amplitude must be 'rms' or 'range', got {method!r}")


def _last_seen_index(seen: np.ndarray) -> np.ndarray:
    """``[N, T]`` index of the last seen sample at or before t (-1 before the first)."""
    index = np.where(seen, np.arange(seen.shape[-1])[None, :], -1)
    return np.maximum.accumulate(index, axis=-1)


def _finish(theta: np.ndarray, omega: np.ndarray, seen: np.ndarray, rate: float, warmup_s: float) -> np.ndarray:
    """Apply the shared gap and warm-up policies to raw phases ``theta [N, T]``.

    At unseen samples: theta(t_last) + omega(t_last) (t - t_last) / rate, t_last the last seen
    sample; NaN before the first seen sample and during the first ``warmup_s`` after it.
    """
    n, t = theta.shape
    last = _last_seen_index(seen)
    rows = np.arange(n)[:, None]
    safe = np.maximum(last, 0)
    steps = (np.arange(t)[None, :] - safe) / rate
    out = theta[rows, safe] + np.nan_to_num(omega[rows, safe]) * steps
    out = np.where(last >= 0, out, np.nan)
    first = np.where(seen.any(-1), seen.argmax(-1), t)
    warm = np.arange(t)[None, :] < (first[:, None] + _samples(warmup_s, rate))
    return _wrap(np.where(warm, np.nan, out))


def _phase_rate(theta: np.ndarray, window, rate: float) -> np.ndarray:
    """Causal mean phase velocity (rad/s) over the last ``window`` samples of ``theta [N, T]`` (no NaN).

    ``window`` is an int or an ``[N, T]`` array of per-sample window lengths.
    """
    unwrapped = np.unwrap(theta, axis=-1)
    now = np.arange(theta.shape[-1])[None, :]
    # Never reach back to sample 0, whose phase may be that of a (numerically) zero signal.
    start = np.maximum(now - np.asarray(window), np.minimum(now, 1))
    lagged = unwrapped[np.arange(theta.shape[0])[:, None], start]
    return (unwrapped - lagged) * rate / np.maximum(now - start, 1)


def _frequency(theta: np.ndarray, omega: np.ndarray, window_s, rate: float, lowest_hz: float) -> np.ndarray:
    """Phase velocity of ``theta`` over ``window_s`` seconds, or over one period 2 pi / ``omega``
    of the previous estimate if ``window_s == "period"`` (between 0.3 s and 1 / ``lowest_hz``)."""
    if window_s == "period":
        period = np.round(TWO_PI * rate / np.maximum(np.nan_to_num(omega), TWO_PI * lowest_hz))
        window = np.clip(period, _samples(0.3, rate), _samples(1.0 / lowest_hz, rate)).astype(np.int64)
        return _phase_rate(theta, window, rate)
    return _phase_rate(theta, _samples(window_s, rate), rate)


# ---------------------------------------------------------------------------------------
# 1. Phase portrait.


def phase_portrait(
    x,
    rate: float,
    amplitude_window_s: float = 8.0,
    amplitude: str = "rms",
    smoothing_hz: float | None = 0.8,
    centre: bool = True,
    frequency_window_s: float | str | None = "period",
    cycles: float | None = 2.0,
    warmup_s: float = 2.0,
):
    """Phase-portrait estimate theta = atan2(-v / A_v, (x - c) / A_x), ``[N, T]``.

    * ``v`` is the backward difference (x_t - x_{t-1}) * rate; it belongs to t - 1/2, so the
      position is taken at the same instant, (x_t + x_{t-1}) / 2, and the half-sample delay is
      added back as omega_hat / (2 rate).
    * ``c`` and ``A_x`` track the centre and amplitude of x, ``A_v`` the amplitude of v, over
      the past ``amplitude_window_s`` seconds: ``amplitude="rms"`` (mean and sqrt(2) * std) or
      ``"range"`` (mid-range and half range, i.e. the running max-abs about the mid-range).
      ``centre=False`` takes c = 0 (trusts the calibration's centre).
    * ``smoothing_hz``: None (no smoothing) or the cut-off of a causal 2nd-order Butterworth
      low-pass applied to x first; its phase lag at omega_hat is added back.
    * omega_hat: A_v / A_x (rad/s, the frequency of a sinusoid with those amplitudes) if
      ``frequency_window_s`` is None; otherwise the mean phase velocity of that first estimate
      over the last ``frequency_window_s`` seconds, and the velocity is then normalised by
      omega_hat A_x instead of A_v. omega_hat also extrapolates the phase through gaps.
    * ``cycles``: if set, a second pass recomputes c and A_x (and A_v) over the last ``cycles``
      periods 2 pi / omega_hat (at most ``amplitude_window_s``), so that a centre is never the
      mean over a fractional number of periods ("rms" only).

    For x = cos(theta): v = -sin(theta) dtheta/dt, so atan2(-v, x) = theta (labels' convention).
    """
    values, restore = _as_array(x)
    seen = np.isfinite(values)
    filled = fill_gaps(values)
    filled = np.where(np.isfinite(filled), filled, 0.0)  # all-NaN rows
    if smoothing_hz is not None:
        sos = scipy.signal.butter(2, smoothing_hz, btype="low", fs=rate, output="sos")
        zi = scipy.signal.sosfilt_zi(sos)[:, None, :] * filled[None, :, :1]  # start at rest at x[0]
        filled, _ = scipy.signal.sosfilt(sos, filled, axis=-1, zi=zi)
    previous = np.concatenate([filled[:, :1], filled[:, :-1]], axis=-1)
    velocity = (filled - previous) * rate
    midpoint = 0.5 * (filled + previous)
    usable = seen.copy()
    usable[:, 0] = False  # no velocity at the first sample
    tiny = 1e-12

    def portrait(window):
        middle, amp_x = _running_stats(midpoint, usable, window, amplitude)
        _, amp_v = _running_stats(velocity, usable, window, amplitude)
        middle = middle if centre else np.zeros_like(middle)
        position = (midpoint - middle) / np.maximum(amp_x, tiny)
        return position, amp_x, amp_v

    longest = _samples(amplitude_window_s, rate)
    position, amp_x, amp_v = portrait(longest)
    omega = amp_v / np.maximum(amp_x, tiny)
    theta = np.arctan2(-velocity / np.maximum(amp_v, tiny), position)
    if frequency_window_s is not None:
        omega = _frequency(np.where(np.isfinite(theta), theta, 0.0), omega, frequency_window_s, rate, 0.1)
        omega = np.maximum(omega, TWO_PI * 0.05)
    if cycles is not None:
        period = TWO_PI * rate / np.maximum(np.nan_to_num(omega), TWO_PI * 0.05)
        position, amp_x, amp_v = portrait(np.clip(np.round(cycles * period), 2, longest).astype(np.int64))
        if frequency_window_s is None:
            omega = amp_v / np.maximum(amp_x, tiny)
    if frequency_window_s is not None:
        theta = np.arctan2(-velocity / (omega * np.maximum(amp_x, tiny)), position)
    else:
        theta = np.arctan2(-velocity / np.maximum(amp_v, tiny), position)
    theta = theta + omega / (2.0 * rate)
    if smoothing_hz is not None:
        theta = theta + _lowpass_lag(sos, omega, rate)
    theta = np.where(np.isfinite(theta), theta, 0.0)
    omega = np.where(np.isfinite(omega), omega, 0.0)
    return restore(_finish(theta, omega, seen, rate, warmup_s))


def _lowpass_lag(sos: np.ndarray, omega: np.ndarray, rate: float) -> np.ndarray:
    """Phase lag (rad, >= 0) of the filter ``sos`` at angular frequencies ``omega [N, T]`` (rad/s)."""
    frequency = np.clip(np.nan_to_num(omega) / TWO_PI, 0.0, 0.45 * rate)
    _, response = scipy.signal.sosfreqz(sos, worN=frequency.ravel(), fs=rate)
    return -np.angle(response).reshape(frequency.shape)


# ---------------------------------------------------------------------------------------
# 2. Endpoint-corrected Hilbert transform.


def echt_kernel(window: int, rate: float, band: tuple[float, float], order: int = 2) -> np.ndarray:
    """The ecHT as a complex causal FIR filter: ``h [window]``, analytic(t) = sum_m h[m] x[t - m].

    ecHT (Schreglmann et al. 2021): X = FFT(last window); keep the positive frequencies
    (x2, DC and Nyquist x1, negative 0); multiply by the frequency response H of a causal
    Butterworth band-pass (``order``, ``band`` in Hz) at the FFT bins; inverse FFT; the last
    sample is the analytic signal at t. Every step is linear in the window, so the last sample
    is sum_n x[t - window + 1 + n] g[n] with g the time-reversed ``h = IFFT(c * H)``.
    """
    sos = scipy.signal.butter(order, list(band), btype="bandpass", fs=rate, output="sos")
    half = window // 2
    _, response = scipy.signal.sosfreqz(sos, worN=np.arange(half + 1) * rate / window, fs=rate)
    spectrum = np.zeros(window, dtype=np.complex128)
    spectrum[0] = response[0]
    spectrum[1 : (window + 1) // 2] = 2.0 * response[1 : (window + 1) // 2]
    if window % 2 == 0:
        spectrum[half] = response[half]
    return np.fft.ifft(spectrum)


def _causal_fir(values: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """``sum_m kernel[m] values[..., t - m]`` for every t, the samples before 0 held at values[..., 0].

    A direct (time-domain) filter, so that the output at t is bit-for-bit independent of the
    samples after t (an FFT convolution's rounding error is not).
    """
    pad = len(kernel) - 1
    padded = np.concatenate([np.repeat(values[:, :1], pad, axis=-1), values], axis=-1)
    return scipy.signal.lfilter(kernel, [1.0], padded, axis=-1)[:, pad:]


def echt(
    x,
    rate: float,
    window_s: float = 2.0,
    band: tuple[float, float] | str = "adaptive",
    cycles: float | None = 1.0,
    bandwidth: float = 8.0,
    order: int = 2,
    frequency_range: tuple[float, float] = (0.15, 2.5),
    frequency_window_s: float | str = "period",
    grid: int = 96,
    passes: int = 2,
    warmup_s: float = 2.0,
):
    """Endpoint-corrected Hilbert transform phase, ``[N, T]`` (see :func:`echt_kernel`).

    * ``band=(low, high)``: a fixed Butterworth band-pass (Hz), FFT window ``window_s``.
    * ``band="adaptive"`` (default): the band follows the dominant frequency f0 of the recent
      signal, [f0 / bandwidth, f0 * bandwidth] (geometric centre f0, where the band-pass has
      zero phase), and the FFT window is ``cycles`` periods 1 / f0 (at least 0.5 s; ``cycles``
      None: ``window_s``). A bank of ``grid`` log-spaced centres spans ``frequency_range``;
      each sample takes the nearest. f0 comes from the phase velocity, causally:
      first of a wide-band ecHT (band ``frequency_range``, window ``window_s``, over the last
      2 s), then, ``passes`` times, of the adaptive ecHT itself over the last
      ``frequency_window_s`` seconds, or over one period of the previous f0 (``"period"``,
      default: a mean over a whole cycle is free of the within-cycle ripple of a
      non-sinusoidal movement).
    * Tuned (docs/decisions/008-estimator-baselines.md): one-period windows put f0 on an FFT bin, and a wide band
      (factor 8) keeps the harmonics that the Hilbert labels also contain.

    Samples before the first one are held at its value (the band-pass rejects a constant).
    Gaps are filled by linear interpolation for the transform (at t after a gap, the filled
    samples depend only on samples <= t) and extrapolated (module doc) while they last.
    """
    values, restore = _as_array(x)
    seen = np.isfinite(values)
    filled = fill_gaps(values)
    filled = np.where(np.isfinite(filled), filled, 0.0)  # all-NaN rows

    def window_for(centre: float | None) -> int:
        if cycles is not None and centre is not None:
            return max(_samples(cycles / centre, rate), _samples(0.5, rate))
        return _samples(window_s, rate)

    low, high = frequency_range
    wide = np.angle(_causal_fir(filled, echt_kernel(window_for(None), rate, (low, high), order)))
    omega = _phase_rate(wide, _samples(2.0 if frequency_window_s == "period" else frequency_window_s, rate), rate)
    if isinstance(band, str):
        if band != "adaptive":
            raise ValueError(f"band must be (low, high) or 'adaptive', got {band!r}")
        if passes < 1:
            raise ValueError(f"passes must be >= 1, got {passes}")
        centres = np.geomspace(low, high, grid)
        for _ in range(passes):
            f0 = np.clip(omega / TWO_PI, centres[0], centres[-1])
            index = _nearest(np.log(f0), np.log(centres))
            theta = np.zeros_like(filled)
            for k, centre in enumerate(centres):
                rows = (index == k).any(-1)
                if not rows.any():
                    continue
                edges = (centre / bandwidth, min(centre * bandwidth, 0.45 * rate))
                kernel = echt_kernel(window_for(centre), rate, edges, order)
                phase_k = np.angle(_causal_fir(filled[rows], kernel))
                theta[rows] = np.where(index[rows] == k, phase_k, theta[rows])
            omega = _frequency(theta, omega, frequency_window_s, rate, low)
    else:
        theta = np.angle(_causal_fir(filled, echt_kernel(window_for(None), rate, tuple(band), order)))
        omega = _frequency(theta, omega, frequency_window_s, rate, low)
    return restore(_finish(theta, omega, seen, rate, warmup_s))


def _nearest(values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Index of the nearest entry of the sorted ``grid`` for each of ``values``."""
    right = np.clip(np.searchsorted(grid, values), 1, len(grid) - 1)
    left = right - 1
    return np.where(np.abs(values - grid[left]) <= np.abs(values - grid[right]), left, right)


# ---------------------------------------------------------------------------------------
# 3. Adaptive frequency oscillator.


def adaptive_oscillator(
    x,
    rate: float,
    coupling: float = 10.0,
    frequency_gain: float | None = 5.0,
    relative_gains: bool = False,
    learning_rate: float = 0.0,
    harmonics: int = 0,
    amplitude_window_s: float = 20.0,
    cycles: float | None = 2.0,
    initial_frequency_hz: float | tuple[float, ...] = (0.25, 0.5, 1.0, 2.0),
    selection_time_s: float = 2.0,
    frequency_range: tuple[float, float] = (0.1, 3.0),
    warmup_s: float = 2.0,
):
    """Adaptive-frequency phase oscillator (Righetti et al. 2006; Ronsse et al. 2011), ``[N, T]``.

    With the input normalised by a causal running centre and amplitude, u = (x - c) / A_x
    (mean and sqrt(2) * std over the last ``cycles`` periods 2 pi / omega of the oscillator,
    at most ``amplitude_window_s``; ``cycles=None``: over ``amplitude_window_s``):

        e      = u - (a0 + a1 cos phi + sum_{i=2..H} (a_i cos i phi + b_i sin i phi))
        phi'   = omega - K e sin phi
        omega' = -K_omega e sin phi                 (K = ``coupling``, K_omega = ``frequency_gain``)
        a0'    = eta e,   a1' = eta e cos phi,   a_i' = eta e cos i phi,   b_i' = eta e sin i phi

    integrated with explicit Euler steps of 1/rate (a0 = 0, a1 = 1 at the start); the output is
    phi. Only the cosine of the fundamental is learned (no b1), so phi = 0 stays at the maximum
    of x (labels' convention): for x = cos theta the locked state is phi = theta.
    ``harmonics`` H >= 2 adds a Fourier model of the waveform (Ronsse et al.).
    ``relative_gains``: K = coupling * omega and K_omega = frequency_gain * omega^2 (gains per
    radian of phase; with coupling < 2 the oscillator cannot stall, see below).

    Acquisition. An oscillator started far from the movement frequency can lock onto the wrong
    ratio (e.g. 1:2) and, with K / 2 > omega, stall (the -K a1 cos phi sin phi part of the
    coupling then has fixed points). So a bank of oscillators starts at each of
    ``initial_frequency_hz`` (phase 0) and each sample outputs the one with the smallest running
    mean of e^2 (exponential, ``selection_time_s``). omega is clipped to ``frequency_range`` (Hz).
    During a gap e = 0: the oscillators free-run at omega, which is the extrapolation.
    """
    values, restore = _as_array(x)
    seen = np.isfinite(values)
    n, t_len = values.shape
    starts = np.atleast_1d(np.asarray(initial_frequency_hz, dtype=np.float64))
    bank = len(starts)
    # Rows of the bank: trajectory i, start frequency j -> row i * bank + j.
    inputs = _NormalisedInput(np.repeat(values, bank, axis=0), np.repeat(seen, bank, axis=0), rate,
                              amplitude_window_s, cycles)
    oscillators = _Oscillators.start(n, starts, harmonics)
    gains = _OscillatorGains(coupling, frequency_gain, relative_gains, learning_rate, frequency_range,
                             1.0 - math.exp(-1.0 / (selection_time_s * rate)), 1.0 / rate)
    m = n * bank
    theta = np.empty((m, t_len))
    omegas = np.empty((m, t_len))
    scores = np.empty((m, t_len))
    for t in range(t_len):
        _oscillator_step(oscillators, inputs.at(t, oscillators.omega), gains)
        theta[:, t] = oscillators.phi
        omegas[:, t] = oscillators.omega
        scores[:, t] = oscillators.square_error
    theta, omegas = _best_of_bank(theta, omegas, scores, n, bank)
    # The free run through a gap is the extrapolation; _finish reproduces it (phi advances by
    # omega dt with e = 0, and the selection is frozen) and applies the warm-up.
    return restore(_finish(theta, omegas, seen, rate, warmup_s))


class _NormalisedInput:
    """The oscillators' input ``u = (x - c) / A_x`` of the bank's rows ``values [M, T]``, one
    sample at a time: centre and amplitude (mean and sqrt(2) * std) over the last ``cycles``
    periods of each row's current omega, at most ``amplitude_window_s``, or (``cycles=None``)
    over ``amplitude_window_s``. NaN where the amplitude is not measured yet (or unseen)."""

    def __init__(self, values: np.ndarray, seen: np.ndarray, rate: float, amplitude_window_s: float,
                 cycles: float | None):
        self.values, self.rate, self.cycles = values, rate, cycles
        self.longest = _samples(amplitude_window_s, rate)
        m = len(values)
        self.rows = np.arange(m)
        if cycles is None:
            middle, amp = _running_stats(values, seen, self.longest, "rms")
            self.u_all = (values - middle) / np.where(amp > 1e-9, amp, np.nan)
        else:  # normalised sample by sample, over the last `cycles` periods of the current omega
            v = np.where(seen, values, 0.0)
            self.sums = [np.concatenate([np.zeros((m, 1)), np.cumsum(a, axis=-1)], axis=-1) for a in (seen * 1.0, v, v * v)]

    def at(self, t: int, omega: np.ndarray) -> np.ndarray:
        """``u [M]`` at sample ``t``, the oscillators at angular frequencies ``omega [M]``."""
        if self.cycles is None:
            return self.u_all[:, t]
        window = np.clip(np.round(self.cycles * TWO_PI * self.rate / omega), 2, self.longest).astype(np.int64)
        start = np.maximum(t + 1 - window, 0)
        count, total, square = (a[:, t + 1] - a[self.rows, start] for a in self.sums)
        mean = total / np.maximum(count, 1.0)
        amp = np.sqrt(2.0 * np.maximum(square / np.maximum(count, 1.0) - mean * mean, 0.0))
        # Until two distinct samples are seen the amplitude is 0: no measurement yet.
        return (self.values[:, t] - mean) / np.where(amp > 1e-9, amp, np.nan)


@dataclass
class _OscillatorGains:
    """The constants of :func:`adaptive_oscillator`'s update (see its docstring)."""

    coupling: float
    frequency_gain: float | None
    relative_gains: bool
    learning_rate: float
    frequency_range: tuple[float, float]  # Hz
    smoothing: float  # per-sample weight of the running mean of e^2 (selection)
    dt: float


@dataclass
class _Oscillators:
    """The bank's state, one row per (trajectory, start frequency): phase, angular frequency,
    waveform coefficients (a0, a1; a_i, b_i of the harmonics 2..H) and the running mean of e^2."""

    phi: np.ndarray
    omega: np.ndarray
    a0: np.ndarray
    a1: np.ndarray
    orders: np.ndarray  # the harmonics 2..H
    a_h: np.ndarray
    b_h: np.ndarray
    square_error: np.ndarray

    @classmethod
    def start(cls, n: int, starts: np.ndarray, harmonics: int) -> "_Oscillators":
        """``n`` trajectories' oscillators at phase 0 and each of ``starts`` (Hz); a0 = 0, a1 = 1."""
        m = n * len(starts)
        orders = np.arange(2, harmonics + 1)
        return cls(phi=np.zeros(m), omega=np.tile(TWO_PI * starts, n), a0=np.zeros(m), a1=np.ones(m), orders=orders,
                   a_h=np.zeros((m, len(orders))), b_h=np.zeros((m, len(orders))), square_error=np.zeros(m))


def _oscillator_step(osc: _Oscillators, u: np.ndarray, gains: _OscillatorGains) -> None:
    """One explicit Euler step of every oscillator on its input ``u [M]`` (NaN: none, e = 0), in place."""
    on = np.isfinite(u)
    c, s = np.cos(osc.phi), np.sin(osc.phi)
    model = osc.a0 + osc.a1 * c
    if len(osc.orders):
        ci, si = np.cos(osc.orders * osc.phi[:, None]), np.sin(osc.orders * osc.phi[:, None])
        model = model + (osc.a_h * ci + osc.b_h * si).sum(-1)
    e = np.where(on, np.nan_to_num(u) - model, 0.0)
    omega, dt, eta = osc.omega, gains.dt, gains.learning_rate
    k_phase = gains.coupling * omega if gains.relative_gains else gains.coupling
    k_omega = ((gains.frequency_gain if gains.frequency_gain is not None else gains.coupling)
               * (omega * omega if gains.relative_gains else 1.0))
    osc.square_error = np.where(on, osc.square_error + gains.smoothing * (e * e - osc.square_error), osc.square_error)
    phi = osc.phi + dt * (omega - k_phase * e * s)
    w_low, w_high = TWO_PI * gains.frequency_range[0], TWO_PI * gains.frequency_range[1]
    osc.omega = np.clip(omega - dt * k_omega * e * s, w_low, w_high)
    osc.a0 = osc.a0 + dt * eta * e
    osc.a1 = osc.a1 + dt * eta * e * c
    if len(osc.orders):
        osc.a_h = osc.a_h + dt * eta * e[:, None] * ci
        osc.b_h = osc.b_h + dt * eta * e[:, None] * si
    osc.phi = np.remainder(phi + math.pi, TWO_PI) - math.pi


def _best_of_bank(theta: np.ndarray, omegas: np.ndarray, scores: np.ndarray, n: int,
                  bank: int) -> tuple[np.ndarray, np.ndarray]:
    """Phases and frequencies ``[n, T]`` of the bank's oscillator with the smallest running mean
    of e^2 at each sample (rows ``[n * bank, T]``, trajectory-major)."""
    t_len = theta.shape[-1]
    best = scores.reshape(n, bank, t_len).argmin(1)[:, None, :]
    theta = np.take_along_axis(theta.reshape(n, bank, t_len), best, 1)[:, 0]
    omegas = np.take_along_axis(omegas.reshape(n, bank, t_len), best, 1)[:, 0]
    return theta, omegas


# ---------------------------------------------------------------------------------------
# Registry.

BASELINES: dict[str, Callable] = {
    "phase_portrait": phase_portrait,
    "echt": echt,
    "afo": adaptive_oscillator,
}


def estimate_baseline(name: str, calibrated_positions, rate: float, **kwargs):
    """Phases ``[N, T]`` of calibrated positions ``[N, T, 3]`` (or ``[T, 3]``) by baseline ``name``.

    Takes the x coordinate (the calibrated movement axis) and calls ``BASELINES[name]`` with
    ``kwargs``; the result has the kind (numpy / torch) of the input.
    """
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose from {sorted(BASELINES)}")
    if calibrated_positions.shape[-1] != 3:
        raise ValueError(f"calibrated positions must be [..., T, 3], got {list(calibrated_positions.shape)}")
    return BASELINES[name](calibrated_positions[..., 0], rate, **kwargs)
