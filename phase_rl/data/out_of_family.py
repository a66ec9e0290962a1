"""Out-of-family synthetic motion: a model of hand strokes other than the training generator's.

:mod:`phase_rl.data.synthetic` warps a latent phase and draws a periodic waveform of it; here
there is no latent phase. A trial is a sequence of point-to-point **minimum-jerk strokes**
(x = x0 + (x1 - x0)(10 s^3 - 15 s^4 + 6 s^5)) between the two turning points, so:

* the outward and the return stroke last differently long (ratio ``stroke_ratio``);
* the hand **dwells** at each turning point (``dwell_s``), and some strokes **hesitate**: they
  stop part-way for ``hesitation_s`` (probability ``hesitation_probability``), then go on;
* the **amplitude drifts** slowly (±``amplitude_drift`` over the trial) and the **axis wobbles**
  (a slow rotation of up to ``wobble_deg``), with a small curvature of the path;
* white sensor noise of ``noise_m`` (1–2 mm), a random 3-D orientation and position.

The phase has no closed form: the labels are the offline PCA + Hilbert phase, as for every
set. ``Trajectory.extra`` holds the draws as condition tags (``amplitude_mm_pp``,
``frequency_hz``, ``turn_dwell_s``: the trial's mean dwell, ``hesitations``: their count,
``axis``: the stroke's direction in the lab). Used only as a test set (docs/protocol.md, set ``ood``); never trained on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from phase_rl.data.config import OutOfFamilyConfig
from phase_rl.data.trajectory import Trajectory


@dataclass
class _Mover:
    """A participant's persistent traits."""

    frequency: float
    amplitude: float
    ratio: float
    dwell: float
    rotation: np.ndarray
    station: np.ndarray


def minimum_jerk(s: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile from 0 to 1 over ``s`` in [0, 1]."""
    return s ** 3 * (10.0 - 15.0 * s + 6.0 * s * s)


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def _slow_wave(rng: np.random.Generator, times: np.ndarray) -> np.ndarray:
    """A sinusoid in [-1, 1] of random period 15-40 s and phase: a slow drift."""
    return np.sin(2 * math.pi * times / rng.uniform(15.0, 40.0) + rng.uniform(0, 2 * math.pi))


def _mover(cfg: OutOfFamilyConfig, p: int) -> _Mover:
    rng = np.random.default_rng([cfg.seed, 1, p])
    return _Mover(
        frequency=_log_uniform(rng, *cfg.frequency_hz), amplitude=_log_uniform(rng, *cfg.amplitude_m),
        ratio=_log_uniform(rng, *cfg.stroke_ratio), dwell=float(rng.uniform(*cfg.dwell_s)),
        rotation=Rotation.random(random_state=rng).as_matrix(),
        station=rng.uniform(0.5, 2.0) * rng.standard_normal(3) / math.sqrt(3.0),
    )


def _segments(cfg: OutOfFamilyConfig, mover: _Mover, rng: np.random.Generator) -> list[tuple[float, float, float]]:
    """(duration s, start, end) of the strokes and pauses along the axis (turning points ±1),
    enough to cover the trial; a pause has start == end."""
    segments, position, total = [], -1.0, 0.0
    while total < cfg.duration_s + 2.0:
        period = 1.0 / (mover.frequency * math.exp(rng.normal(0.0, 0.05)))
        dwell = min(mover.dwell * math.exp(rng.normal(0.0, 0.2)), 0.3 * period)
        moving = period - 2.0 * dwell
        for share, target in ((mover.ratio / (1.0 + mover.ratio), 1.0), (1.0 / (1.0 + mover.ratio), -1.0)):
            duration = moving * share
            if rng.uniform() < cfg.hesitation_probability:
                middle = position + (target - position) * rng.uniform(0.3, 0.7)
                segments += [(duration / 2, position, middle), (float(rng.uniform(*cfg.hesitation_s)), middle, middle),
                             (duration / 2, middle, target)]
            else:
                segments.append((duration, position, target))
            segments.append((dwell, target, target))
            position = target
            total += duration + dwell
    return segments


def _axis_position(segments: list[tuple[float, float, float]], times: np.ndarray) -> np.ndarray:
    """The position along the axis ``[T]`` at ``times`` of the piecewise minimum-jerk path."""
    durations = np.array([d for d, _, _ in segments])
    starts = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
    index = np.clip(np.searchsorted(starts, times, side="right") - 1, 0, len(segments) - 1)
    begin = np.array([b for _, b, _ in segments])[index]
    end = np.array([e for _, _, e in segments])[index]
    s = np.clip((times - starts[index]) / np.maximum(durations[index], 1e-9), 0.0, 1.0)
    return begin + (end - begin) * minimum_jerk(s)


def _condition_tags(segments: list[tuple[float, float, float]], duration_s: float) -> dict:
    """What the trial's strokes drew, within its ``duration_s``: the mean dwell at the turning
    points (s) and the number of hesitations (pauses between them)."""
    tags, total, dwells, hesitations = {}, 0.0, [], 0
    for duration, start, end in segments:
        if total >= duration_s:
            break
        if start == end:
            dwells += [duration] if abs(start) == 1.0 else []
            hesitations += abs(start) != 1.0
        total += duration
    tags["turn_dwell_s"] = float(np.mean(dwells)) if dwells else 0.0
    tags["hesitations"] = int(hesitations)
    return tags


def _trial(cfg: OutOfFamilyConfig, mover: _Mover, p: int, trial: int) -> Trajectory:
    rng = np.random.default_rng([cfg.seed, 2, p, trial])
    times = np.arange(int(round(cfg.duration_s * cfg.rate))) / cfg.rate
    segments = _segments(cfg, mover, rng)
    along = _axis_position(segments, times)
    amplitude = mover.amplitude * (1.0 + cfg.amplitude_drift * _slow_wave(rng, times))
    wobble = math.radians(cfg.wobble_deg) * _slow_wave(rng, times)
    x = amplitude * along
    local = np.stack([x * np.cos(wobble), x * np.sin(wobble), 0.08 * amplitude * (1.0 - along ** 2)], -1)
    local += rng.standard_normal(local.shape) * rng.uniform(*cfg.noise_m)
    positions = local @ mover.rotation.T + mover.station
    return Trajectory(positions=positions, rate=cfg.rate, group=1, participant=p + 1, condition="ood",
                      trial=trial + 1, source="out_of_family", marker="hand",
                      extra={"frequency_hz": mover.frequency, "amplitude_m": mover.amplitude,
                             "amplitude_mm_pp": 2000.0 * mover.amplitude,  # amplitude_m: half peak to peak
                             "stroke_ratio": mover.ratio, "dwell_s": mover.dwell, "axis": mover.rotation[:, 0].tolist(),
                             **_condition_tags(segments, cfg.duration_s)})


def generate_out_of_family(cfg: OutOfFamilyConfig | None = None) -> list[Trajectory]:
    """``participants x trials`` trajectories, deterministic from ``cfg.seed``."""
    cfg = cfg if cfg is not None else OutOfFamilyConfig()
    movers = [_mover(cfg, p) for p in range(cfg.participants)]
    return [_trial(cfg, movers[p], p, t) for p in range(cfg.participants) for t in range(cfg.trials)]
