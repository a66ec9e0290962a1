"""The phase portrait one sample at a time: :func:`phase_rl.signal.baselines.phase_portrait`'s
streaming step, for the closed loop (and any live use).

:class:`PhasePortraitStream` keeps, per row, the low-pass filter's state and ring buffers of
the running sums and of the unwrapped phase, so that a sample costs O(1) instead of a pass
over the history. It computes what the batch function computes at the newest sample, to
rounding (``tests/test_baselines.py`` checks it to 1e-9 rad), for inputs that are measured
from their first seen sample on (leading NaN allowed: a calibration buffer filling). Through
a later gap it extrapolates the phase at its frequency estimate like the batch function; after
the gap it restarts the filter at the new sample, where the batch function interpolates over
the gap with the sample after it (which a stream cannot know), so the two differ until the
running windows have forgotten the gap. Only ``amplitude="rms"`` streams.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.signal

TWO_PI = 2.0 * math.pi
TINY = 1e-12
LOWEST_HZ = 0.1  # the frequency window's floor, as in phase_portrait
FLOOR_HZ = 0.05  # the floor of omega_hat


class _Ring:
    """The last ``size`` values of an ``[N, ...]`` quantity, oldest overwritten; ``ago(k)``: k samples back."""

    def __init__(self, rows: int, size: int, width: int):
        self.values = np.zeros((rows, size, width))
        self.size = size
        self.now = -1

    def push(self, value: np.ndarray) -> None:
        self.now += 1
        self.values[:, self.now % self.size] = value

    def ago(self, lag: np.ndarray) -> np.ndarray:
        """Rows' values ``lag [N]`` samples before the newest (``lag < size``)."""
        return self.values[np.arange(len(lag)), (self.now - lag) % self.size]


class PhasePortraitStream:
    """``step(x [N]) -> phase [N]`` (NaN during warm-up), with the parameters of ``phase_portrait``."""

    def __init__(self, rows: int, rate: float, amplitude_window_s: float = 8.0, amplitude: str = "rms",
                 smoothing_hz: float | None = 0.8, centre: bool = True,
                 frequency_window_s: float | str | None = "period", cycles: float | None = 2.0, warmup_s: float = 2.0):
        if amplitude != "rms":
            raise ValueError(f"PhasePortraitStream: only amplitude='rms' streams, got {amplitude!r}")
        self.rate, self.centre, self.cycles = float(rate), centre, cycles
        self.frequency_window_s = frequency_window_s
        self.longest = max(int(round(amplitude_window_s * rate)), 1)
        self.warmup = max(int(round(warmup_s * rate)), 1)
        self.sos = None if smoothing_hz is None else scipy.signal.butter(2, smoothing_hz, btype="low", fs=rate, output="sos")
        self.rows = rows
        self.t = np.full(rows, -1)  # each row's sample index since its start (reset)
        self.first = np.full(rows, -1)  # index of the first seen sample (-1: none yet)
        self.last = np.full(rows, -1)  # index of the last seen sample
        self.zi = None if self.sos is None else np.zeros((self.sos.shape[0], rows, 2))
        self.previous = np.full(rows, np.nan)  # the filtered value of the previous sample
        # prefix sums (count, midpoint, midpoint^2, velocity, velocity^2) over the usable samples
        self.totals = np.zeros((rows, 5))
        self.prefix = _Ring(rows, self.longest + 1, 5)
        self.prefix.push(self.totals)  # total before the first sample
        self.unwrapped = _Ring(rows, max(self.longest, int(round(rate / LOWEST_HZ))) + 1, 1)
        self.correction = np.zeros(rows)  # np.unwrap's running correction
        self.theta_raw = np.zeros(rows)  # the first-pass phase of the previous sample (NaN -> 0)
        self.theta_last = np.zeros(rows)  # the output's phase and frequency at the last seen sample
        self.omega_last = np.zeros(rows)

    def _filter(self, x: np.ndarray, seen: np.ndarray) -> np.ndarray:
        """The low-pass output; a row's first seen sample starts the filter at rest there.
        Unseen samples hold the last value (a stream cannot interpolate a gap)."""
        starting = seen & np.isnan(self.previous)
        held = np.where(seen, x, self.previous)
        if self.sos is None:
            return held
        for row in np.flatnonzero(starting):
            self._start_filter(row, x[row])
        value = np.where(np.isfinite(held), held, 0.0)
        out, self.zi = scipy.signal.sosfilt(self.sos, value[:, None], axis=-1, zi=self.zi)
        return np.where(np.isfinite(held), out[:, 0], np.nan)

    def _start_filter(self, row: int, x: float) -> None:
        """Start ``row``'s filter at rest at ``x``, run over its unseen samples as if they were
        ``x`` (the batch function holds the first value over them): the same state to rounding."""
        zi = scipy.signal.sosfilt_zi(self.sos) * x
        leading = int(self.t[row])
        if leading > 0:
            out, zi = scipy.signal.sosfilt(self.sos, np.full(leading, x), zi=zi)
            self.previous[row] = out[-1]
        self.zi[:, row] = zi

    def _stats(self, window: np.ndarray) -> tuple[np.ndarray, ...]:
        """(centre, A_x, A_v) over the last ``window [N]`` samples (fewer at the start)."""
        lag = np.minimum(window, self.t + 1)
        total = self.totals - self.prefix.ago(lag)
        count = np.where(total[:, 0] > 0, total[:, 0], np.nan)
        mean_x, mean_v = total[:, 1] / count, total[:, 3] / count
        amp_x = np.sqrt(2.0 * np.maximum(total[:, 2] / count - mean_x * mean_x, 0.0))
        amp_v = np.sqrt(2.0 * np.maximum(total[:, 4] / count - mean_v * mean_v, 0.0))
        return (mean_x if self.centre else np.zeros_like(mean_x)), amp_x, amp_v

    def _phase_rate(self, theta: np.ndarray, window: np.ndarray) -> np.ndarray:
        """np.unwrap's running phase, and its mean velocity over the last ``window [N]`` samples."""
        step = theta - self.theta_raw
        wrapped = np.mod(step + math.pi, TWO_PI) - math.pi
        wrapped = np.where((wrapped == -math.pi) & (step > 0), math.pi, wrapped)
        jump = np.where(np.abs(step) < math.pi, 0.0, wrapped - step)
        self.correction = self.correction + np.where(self.t > 0, jump, 0.0)
        self.theta_raw = theta
        self.unwrapped.push((theta + self.correction)[:, None])
        now = self.t
        start = np.maximum(now - window, np.minimum(now, 1))
        lagged = self.unwrapped.ago(now - start)[:, 0]
        return (self.unwrapped.ago(np.zeros(self.rows, dtype=np.int64))[:, 0] - lagged) * self.rate / np.maximum(now - start, 1)

    def _frequency(self, theta: np.ndarray, omega: np.ndarray) -> np.ndarray:
        if self.frequency_window_s == "period":
            period = np.round(TWO_PI * self.rate / np.maximum(np.nan_to_num(omega), TWO_PI * LOWEST_HZ))
            low, high = max(int(round(0.3 * self.rate)), 1), max(int(round(self.rate / LOWEST_HZ)), 1)
            window = np.clip(period, low, high).astype(np.int64)
        else:
            window = np.full(self.rows, max(int(round(float(self.frequency_window_s) * self.rate)), 1))
        return np.maximum(self._phase_rate(np.where(np.isfinite(theta), theta, 0.0), window), TWO_PI * FLOOR_HZ)

    def _lag(self, omega: np.ndarray) -> np.ndarray:
        frequency = np.clip(np.nan_to_num(omega) / TWO_PI, 0.0, 0.45 * self.rate)
        _, response = scipy.signal.sosfreqz(self.sos, worN=frequency, fs=self.rate)
        return -np.angle(response)

    def _push_sums(self, filtered: np.ndarray, usable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        previous = np.where(np.isnan(self.previous), filtered, self.previous)
        velocity = (filtered - previous) * self.rate
        midpoint = 0.5 * (filtered + previous)
        self.previous = filtered
        m, v = np.where(usable, midpoint, 0.0), np.where(usable, velocity, 0.0)
        self.totals = self.totals + np.stack([usable.astype(np.float64), m, m * m, v, v * v], -1)
        self.prefix.push(self.totals)
        return midpoint, velocity

    def _raw_phase(self, midpoint: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """theta and omega_hat of the newest sample, before the gap and warm-up policies."""
        middle, amp_x, amp_v = self._stats(np.full(self.rows, self.longest))
        omega = amp_v / np.maximum(amp_x, TINY)
        with np.errstate(invalid="ignore", divide="ignore"):
            theta = np.arctan2(-velocity / np.maximum(amp_v, TINY), (midpoint - middle) / np.maximum(amp_x, TINY))
            if self.frequency_window_s is not None:
                omega = self._frequency(theta, omega)
            if self.cycles is not None:
                period = TWO_PI * self.rate / np.maximum(np.nan_to_num(omega), TWO_PI * FLOOR_HZ)
                window = np.clip(np.round(self.cycles * period), 2, self.longest).astype(np.int64)
                middle, amp_x, amp_v = self._stats(window)
                if self.frequency_window_s is None:
                    omega = amp_v / np.maximum(amp_x, TINY)
            position = (midpoint - middle) / np.maximum(amp_x, TINY)
            scale = omega * np.maximum(amp_x, TINY) if self.frequency_window_s is not None else np.maximum(amp_v, TINY)
            theta = np.arctan2(-velocity / scale, position) + omega / (2.0 * self.rate)
        if self.sos is not None:
            theta = theta + self._lag(omega)
        return np.where(np.isfinite(theta), theta, 0.0), np.where(np.isfinite(omega), omega, 0.0)

    def step(self, x: np.ndarray) -> np.ndarray:
        """The phase ``[N]`` at the newest sample ``x [N]`` (NaN: not measured)."""
        x = np.asarray(x, dtype=np.float64)
        self.t = self.t + 1
        seen = np.isfinite(x)
        self.first = np.where((self.first < 0) & seen, self.t, self.first)
        filtered = self._filter(x, seen)
        midpoint, velocity = self._push_sums(filtered, seen & (self.t > 0))
        theta, omega = self._raw_phase(midpoint, velocity)
        self.theta_last = np.where(seen, theta, self.theta_last)
        self.omega_last = np.where(seen, omega, self.omega_last)
        self.last = np.where(seen, self.t, self.last)
        out = self.theta_last + self.omega_last * (self.t - self.last) / self.rate
        warm = (self.first < 0) | (self.t < self.first + self.warmup)
        out = np.where(warm, np.nan, out)
        wrapped = np.remainder(out + math.pi, TWO_PI) - math.pi
        return np.where(wrapped == -math.pi, math.pi, wrapped)

    def reset(self, rows: np.ndarray) -> None:
        """Forget ``rows [N]`` (bool): their next sample is the first of a new recording.

        The running sums go on accumulating (windows only take differences of them, never
        reaching back past a row's start), so a reset costs no pass over the buffers."""
        self.t = np.where(rows, -1, self.t)
        self.first = np.where(rows, -1, self.first)
        self.last = np.where(rows, -1, self.last)
        self.previous = np.where(rows, np.nan, self.previous)
        self.correction = np.where(rows, 0.0, self.correction)
        self.theta_last = np.where(rows, 0.0, self.theta_last)
        self.omega_last = np.where(rows, 0.0, self.omega_last)
