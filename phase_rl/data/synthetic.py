"""The embedded default dataset: synthetic oscillatory finger motion following the paper's protocol.

The paper's Vicon recordings are not public, so ``generate`` synthesises a dataset with the
same structure (``groups x participants x conditions x trials`` trajectories at ``rate`` Hz)
and the same qualitative features. Every trajectory is built from a latent phase ``phi(t)``
(increasing, 0 at the outward reversal along +PC1):

* **Latent phase.** ``dphi_i/dt = 2 pi f_i (1 + drift s_i(t)) / p_i[k] + K Im(Z e^{-j phi_i})``
  integrated with Euler steps at the sampling rate, after a burn-in (so that the recording
  starts mid-movement). ``s_i`` is smooth noise in ``[-1, 1]`` (slow frequency drift),
  ``p_i[k] = 1 + N(0, jitter)`` is the period factor of latent cycle ``k`` (cycle-to-cycle
  period jitter), ``Z`` the group's mean field. *blinded*: ``K = 0``, each participant at
  their own tempo. *coupled*: ``K = cfg.coupling`` and each participant's frequency (and
  drift) is pulled towards the group's (``cfg.tempo_consensus``), so the group phase-locks.
* **Waveform.** ``psi = w_dwell(w_asym(phi))`` warps the phase (one stroke faster than the
  other; the hand slows to a short dwell at both reversals), ``g(psi) = cos psi + h2 cos(2 psi
  + a2) + h3 cos(3 psi + a3)`` (normalised to half peak-to-peak 1) and
  ``x = A(phi) g(psi)`` with ``A`` varying smoothly from cycle to cycle.
* **Secondary components.** ``y, z`` are ellipse (``sin psi``) / arc (``cos 2 psi``)
  components scaled so that PC1 holds the drawn share of the variance (0.90-0.99),
  including the centre drift and the sensor noise.
* **Near-sinusoidal, regular movers.** In ``cfg.sinusoidal_groups`` each participant's
  harmonics, stroke asymmetry and dwell, and also their period jitter, cycle-to-cycle
  amplitude jitter and tempo drift, are scaled by one factor ``U(0, 0.2)``: movements close
  to the pure, steady ellipse that the closed loop's motion synthesis draws (none in the
  default dataset).
* **Wide motions** (all off by default; ``data=synthetic_wide`` turns them on), each with its
  probability per trajectory: the hand **holds still at every turning point** for
  ``turn_dwell_s`` (the latent phase stops there, beside the short dwell warp above); **stops**
  once for ``stop_s`` at a random point of a stroke, then resumes; **changes tempo** by a factor
  in ``speed_change`` (kept within ``frequency_hz``) over a smooth ramp of 2-4 cycles from a
  random time; moves along a **diagonal axis** (45 deg between two lab axes, or a body
  diagonal: two or three lab components of similar size). Their draws are the condition tags
  of ``Trajectory.extra`` (``amplitude_mm_pp``, ``turn_dwell_s``, ``stops``, ``speed_change``,
  ``speed_change_samples``, ``diagonal``, ``diagonal_axes``). ``amplitude_m`` is half the
  peak-to-peak range: 20-450 mm peak to peak is ``[0.01, 0.225]``.
* **Recording.** Slow drift of the movement centre, white sensor noise, a random 3-D
  rotation (PC1 sign convention of phase_rl.signal.calibration kept: the movement axis's
  largest component is positive) and position offset, occlusion gaps (NaN rows).

Persistent traits are drawn once per participant (seeded by ``(seed, group, participant)``),
session quantities (duration, group tempo drift) once per ``(group, condition, trial)`` and
the rest once per trajectory, each from its own ``numpy.random.SeedSequence`` spawn key,
so that changing the number of trials or groups does not reshuffle the others. The wide-motion
nuisances have keys of their own (one per nuisance and trajectory): turning them on leaves
every other draw, and with them off every dataset, bit-identical.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, replace

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from phase_rl.data.config import SyntheticConfig
from phase_rl.data.trajectory import Trajectory
from phase_rl.errors import PhaseRLError

GENERATOR_VERSION = 2  # bump when the generated data change (part of the cache key)

COUPLED_CONDITIONS = ("coupled",)
UNCOUPLED_CONDITIONS = ("blinded",)

BURN_IN_S = 10.0
SINUSOIDAL_SCALE = 0.2  # participants of cfg.sinusoidal_groups keep at most this share of their departures from a steady sinusoid
_TWO_PI = 2.0 * math.pi
# Spawn-key tags of the three seed levels, and of the wide-motion nuisances of a trajectory
# (_MOTION, one sub-key per nuisance: turning one on leaves every other draw unchanged).
_PARTICIPANT, _SESSION, _TRAJECTORY, _MOTION = 1, 2, 3, 4
_TURN_DWELL, _STOP, _SPEED_CHANGE, _DIAGONAL = 1, 2, 3, 4
DIAGONAL_JITTER_DEG = 3.0  # spread of a diagonal movement axis around the exact diagonal
SPEED_CHANGE_MARGIN = 0.2  # a change of tempo is by at least this share (where data.synthetic.speed_change allows)


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(entropy=int(seed), spawn_key=tuple(int(k) for k in key)))


def _condition_key(name: str) -> int:
    return zlib.crc32(name.encode("utf-8"))


def _is_coupled(name: str) -> bool:
    if name in COUPLED_CONDITIONS:
        return True
    if name in UNCOUPLED_CONDITIONS:
        return False
    raise PhaseRLError(
        f"data.synthetic.conditions: unknown condition {name!r} (expected "
        f"{' or '.join(repr(c) for c in COUPLED_CONDITIONS + UNCOUPLED_CONDITIONS)})"
    )


def check_config(cfg: SyntheticConfig) -> None:
    def pair(key: str, low: float = 0.0) -> None:
        value = getattr(cfg, key)
        if len(value) != 2 or not (low <= value[0] <= value[1]):
            raise PhaseRLError(f"data.synthetic.{key}: expected [low, high] with {low} <= low <= high, got {list(value)}")

    for key in ("duration_s", "frequency_hz", "period_jitter", "amplitude_m", "noise_m", "centre_drift_m", "offset_m", "gap_s",
                "turn_dwell_s", "stop_s", "speed_change"):
        pair(key)
    for key in ("turn_dwell_probability", "stop_probability", "speed_change_probability", "diagonal_probability"):
        if not 0.0 <= getattr(cfg, key) <= 1.0:
            raise PhaseRLError(f"data.synthetic.{key}: must be in [0, 1], got {getattr(cfg, key)}")
    if cfg.speed_change[0] <= 0:
        raise PhaseRLError(f"data.synthetic.speed_change: factors must be positive, got {list(cfg.speed_change)}")
    if cfg.frequency_hz[0] <= 0:
        raise PhaseRLError(f"data.synthetic.frequency_hz: must be positive, got {list(cfg.frequency_hz)}")
    if cfg.amplitude_m[0] <= 0:
        raise PhaseRLError(f"data.synthetic.amplitude_m: must be positive, got {list(cfg.amplitude_m)}")
    if len(cfg.principal_share) != 2 or not (0.5 < cfg.principal_share[0] <= cfg.principal_share[1] < 1.0):
        raise PhaseRLError(f"data.synthetic.principal_share: expected [low, high] in (0.5, 1), got {list(cfg.principal_share)}")
    for key in ("groups", "participants", "trials"):
        if getattr(cfg, key) < 1:
            raise PhaseRLError(f"data.synthetic.{key}: must be >= 1, got {getattr(cfg, key)}")
    if cfg.rate <= 0:
        raise PhaseRLError(f"data.synthetic.rate: must be positive, got {cfg.rate}")
    if cfg.duration_s[0] < 4.0:
        raise PhaseRLError(f"data.synthetic.duration_s: trials must last at least 4 s, got {list(cfg.duration_s)}")
    if not 0.0 <= cfg.frequency_drift < 1.0:
        raise PhaseRLError(f"data.synthetic.frequency_drift: must be in [0, 1), got {cfg.frequency_drift}")
    if not 0.0 <= cfg.amplitude_jitter < 1.0:
        raise PhaseRLError(f"data.synthetic.amplitude_jitter: must be in [0, 1), got {cfg.amplitude_jitter}")
    if not 0.0 <= cfg.harmonics <= 0.25:
        raise PhaseRLError(f"data.synthetic.harmonics: must be in [0, 0.25] (larger adds extra reversals), got {cfg.harmonics}")
    if not 0.0 <= cfg.stroke_asymmetry <= 0.4:
        raise PhaseRLError(f"data.synthetic.stroke_asymmetry: must be in [0, 0.4], got {cfg.stroke_asymmetry}")
    if not 0.0 <= cfg.dwell < _DWELL_TABLE[1][-1]:
        raise PhaseRLError(f"data.synthetic.dwell: must be in [0, {_DWELL_TABLE[1][-1]:.2f}), got {cfg.dwell}")
    if not 0.0 <= cfg.gap_trial_fraction <= 1.0:
        raise PhaseRLError(f"data.synthetic.gap_trial_fraction: must be in [0, 1], got {cfg.gap_trial_fraction}")
    if not 0.0 <= cfg.tempo_consensus <= 1.0:
        raise PhaseRLError(f"data.synthetic.tempo_consensus: must be in [0, 1], got {cfg.tempo_consensus}")
    if cfg.coupling < 0:
        raise PhaseRLError(f"data.synthetic.coupling: must be >= 0, got {cfg.coupling}")
    if not cfg.conditions:
        raise PhaseRLError("data.synthetic.conditions: needs at least one condition")
    if len(set(cfg.conditions)) != len(cfg.conditions):
        raise PhaseRLError(f"data.synthetic.conditions: repeated names in {list(cfg.conditions)}")
    for name in cfg.conditions:
        _is_coupled(name)
    outside = [g for g in cfg.sinusoidal_groups if not 1 <= g <= cfg.groups]
    if outside:
        raise PhaseRLError(f"data.synthetic.sinusoidal_groups: groups {outside} outside 1..{cfg.groups}")


# ---------------------------------------------------------------------------------------
# Waveform: phase warps and the periodic shape.


def _asym_warp(phi: np.ndarray, a: float) -> np.ndarray:
    """``phi + a (1 - cos phi)``: monotonic for |a| < 1; the outward stroke (0 -> pi) lasts
    about ``(1 - 2a/pi) / 2`` of the cycle, i.e. the two strokes differ by ``~2a/pi`` of a cycle."""
    return phi + a * (1.0 - np.cos(phi))


def _dwell_warp(psi: np.ndarray, d: float) -> np.ndarray:
    """``psi - (d/2) sin(2 psi)``: fixes 0 and pi; the phase speed drops to ``1 - d`` at the reversals."""
    return psi - 0.5 * d * np.sin(2.0 * psi)


def _dwell_fraction(d: np.ndarray) -> np.ndarray:
    """Fraction of a cycle spent within 2 % (of the half peak-to-peak) of a reversal, minus a sinusoid's."""
    phi = np.linspace(0.0, _TWO_PI, 8192, endpoint=False)
    near = np.abs(np.cos(_dwell_warp(phi[None, :], d[:, None]))) > 0.98
    return near.mean(-1) - (np.abs(np.cos(phi)) > 0.98).mean()


def _dwell_table() -> tuple[np.ndarray, np.ndarray]:
    d = np.linspace(0.0, 0.97, 98)
    return d, _dwell_fraction(d)


_DWELL_TABLE = _dwell_table()


def _dwell_coefficient(extra_fraction: float) -> float:
    """The warp coefficient ``d`` whose reversals last ``extra_fraction`` of a cycle longer than a sinusoid's."""
    d, fraction = _DWELL_TABLE
    return float(np.interp(extra_fraction, fraction, d))


@dataclass
class _Shape:
    h2: float
    a2: float
    h3: float
    a3: float
    asym: float  # warp coefficient a of _asym_warp
    dwell: float  # warp coefficient d of _dwell_warp
    mid: float = 0.0
    half: float = 1.0

    def raw(self, psi: np.ndarray) -> np.ndarray:
        return np.cos(psi) + self.h2 * np.cos(2.0 * psi + self.a2) + self.h3 * np.cos(3.0 * psi + self.a3)

    def normalise(self) -> "_Shape":
        grid = np.linspace(0.0, _TWO_PI, 4096, endpoint=False)
        values = self.raw(grid)
        self.mid = 0.5 * float(values.max() + values.min())
        self.half = 0.5 * float(values.max() - values.min())
        return self

    def scaled(self, factor: float) -> "_Shape":
        """The shape with its departures from a sinusoid (harmonics, asymmetry, dwell) times ``factor``."""
        return _Shape(h2=self.h2 * factor, a2=self.a2, h3=self.h3 * factor, a3=self.a3, asym=self.asym * factor, dwell=self.dwell * factor)

    def stroke_phase(self, phi: np.ndarray) -> np.ndarray:
        return _dwell_warp(_asym_warp(phi, self.asym), self.dwell)

    def primary(self, psi: np.ndarray) -> np.ndarray:
        return (self.raw(psi) - self.mid) / self.half


# ---------------------------------------------------------------------------------------
# Random building blocks.


def _log_uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(math.exp(rng.uniform(math.log(low), math.log(high)))) if high > low else float(low)


def _smooth_noise(rng: np.random.Generator, n: int, rate: float, knot_s: float, dims: int) -> np.ndarray:
    """``[n, dims]`` smooth random walk (cubic spline through random-walk knots every ``knot_s`` s)."""
    step = max(knot_s * rate, 2.0)
    n_knots = int(math.ceil(n / step)) + 3
    knots = np.cumsum(rng.standard_normal((n_knots, dims)), axis=0)
    shift = rng.uniform(0.0, step)
    positions = np.arange(n_knots) * step - step - shift
    return CubicSpline(positions, knots, axis=0)(np.arange(n, dtype=np.float64))


def _unit_noise(rng: np.random.Generator, n: int, rate: float, knot_s: float) -> np.ndarray:
    """``[n]`` smooth noise, zero-mean, scaled so that its largest excursion is in [0.5, 1]."""
    s = _smooth_noise(rng, n, rate, knot_s, 1)[:, 0]
    s = s - s.mean()
    peak = np.abs(s).max()
    return s / peak * rng.uniform(0.5, 1.0) if peak > 0 else s


def _cycle_interp(values: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Smoothstep interpolation of per-cycle ``values[k]`` (knot k at phase 2 pi k)."""
    u = np.clip(phase / _TWO_PI, 0.0, len(values) - 1.000001)
    k = np.floor(u).astype(np.int64)
    fr = u - k
    fr = fr * fr * (3.0 - 2.0 * fr)
    return values[k] + (values[k + 1] - values[k]) * fr


def _cycle_half_range(values: np.ndarray, phase: np.ndarray) -> float:
    """Median over the complete latent cycles of half the peak-to-peak range of ``values``."""
    cycle = np.floor(phase / _TWO_PI)
    starts = np.flatnonzero(np.diff(cycle)) + 1
    if len(starts) < 2:
        return 0.5 * float(values.max() - values.min())
    high = np.maximum.reduceat(values, starts)[:-1]
    low = np.minimum.reduceat(values, starts)[:-1]
    return 0.5 * float(np.median(high - low))


def _share(cov: np.ndarray) -> float:
    eig = np.linalg.eigvalsh(cov)
    return float(eig[-1] / max(eig.sum(), 1e-300))


def _secondary_scale(base: np.ndarray, secondary: np.ndarray, target: float) -> tuple[float, float]:
    """Scale ``c`` of ``secondary [T, 3]`` such that PC1 of ``base + c secondary`` holds ``target``.

    Returns (c, share achieved). When even c = 0 falls short (large centre drift relative to a
    small amplitude) the secondary component is left out (c = 0).
    """
    b = base - base.mean(0)
    s = secondary - secondary.mean(0)
    n = len(b)
    c0, c2 = b.T @ b / n, s.T @ s / n
    c1 = (b.T @ s + s.T @ b) / n

    def share(c: float) -> float:
        return _share(c0 + c * c1 + c * c * c2)

    top = share(0.0)
    if top <= target:
        return 0.0, top
    # At c = sqrt(tr c0 / tr c2) the secondary holds as much variance as the rest: share <~ 0.5 < target,
    # and share(c) decreases on [0, high] (beyond, a 1-D secondary would become PC1).
    low, high = 0.0, math.sqrt(np.trace(c0) / max(np.trace(c2), 1e-300))
    for _ in range(32):
        mid = 0.5 * (low + high)
        if share(mid) > target:
            low = mid
        else:
            high = mid
    c = 0.5 * (low + high)
    return c, share(c)


# ---------------------------------------------------------------------------------------
# The three seed levels.


@dataclass
class _Participant:
    frequency: float
    amplitude: float
    shape: _Shape
    period_jitter: float
    share: float
    ellipse: float  # weight of sin(psi) (ellipse) vs cos(2 psi) (arc) in the secondary component
    sec_phase: float
    z_weight: float
    z_phase: float
    rotation: np.ndarray
    station: np.ndarray
    irregularity: float = 1.0  # scale of the period jitter, amplitude jitter and tempo drift (< 1: a regular mover)


def _participant(cfg: SyntheticConfig, g: int, p: int) -> _Participant:
    rng = _rng(cfg.seed, _PARTICIPANT, g, p)
    f_low = cfg.frequency_hz[0] * (1.0 + cfg.frequency_drift)
    f_high = cfg.frequency_hz[1] / (1.0 + cfg.frequency_drift)
    frequency = _log_uniform(rng, f_low, max(f_high, f_low))
    amplitude = _log_uniform(rng, cfg.amplitude_m[0], cfg.amplitude_m[1])
    total = rng.uniform(0.3, 1.0) * cfg.harmonics
    split = rng.uniform()
    h2 = split * total * rng.choice([-1.0, 1.0])
    h3 = (1.0 - split) * total
    if rng.uniform() < 0.4:  # flattened (square-ish) rather than sharpened peaks; |h3| < 1/9 keeps one extremum
        h3 = -min(h3, 0.08)
    asym = rng.uniform(-1.0, 1.0) * cfg.stroke_asymmetry * math.pi / 2.0
    dwell = rng.uniform(0.2, 1.0) * cfg.dwell  # extra dwell fraction (converted to a warp coefficient per trial)
    shape = _Shape(h2=h2, a2=rng.normal(0.0, 0.3), h3=h3, a3=rng.normal(0.0, 0.3), asym=asym, dwell=dwell)
    jitter = rng.uniform(cfg.period_jitter[0], cfg.period_jitter[1])
    share = rng.uniform(cfg.principal_share[0], cfg.principal_share[1])
    ellipse = rng.uniform()
    sec_phase = rng.normal(0.0, 0.4)
    z_weight = rng.uniform(0.0, 0.6)
    z_phase = rng.uniform(0.0, _TWO_PI)
    rotation = Rotation.random(random_state=rng).as_matrix()
    direction = rng.standard_normal(3)
    direction /= np.linalg.norm(direction)
    span = cfg.offset_m[1] - cfg.offset_m[0]
    station = direction * rng.uniform(cfg.offset_m[0] + 0.05 * span, cfg.offset_m[1] - 0.05 * span)
    irregularity = 1.0
    if g + 1 in cfg.sinusoidal_groups:  # drawn last, so that the other traits stay the same
        irregularity = rng.uniform(0.0, SINUSOIDAL_SCALE)
        shape = shape.scaled(irregularity)
        jitter *= irregularity
    return _Participant(
        frequency, amplitude, shape, jitter, share, ellipse, sec_phase, z_weight, z_phase, rotation, station, irregularity
    )


@dataclass
class _Session:
    samples: int
    coupled: bool
    tempo_drift: np.ndarray  # [burn + samples] shared drift of the group tempo (coupled trials)
    tempo_factor: float


@dataclass
class _TrialDraw:
    frequency: float
    amplitude: float
    shape: _Shape
    period_factors: np.ndarray  # [C] period factor per latent cycle
    amplitude_factors: np.ndarray  # [C + 1] amplitude factor at each outward reversal
    drift: np.ndarray  # [burn + samples] own tempo drift in [-1, 1]
    phase0: float
    share: float
    rotation: np.ndarray
    offset: np.ndarray
    centre_drift: float
    noise: float
    dwell_fraction: float
    rng: np.random.Generator  # the trajectory's generator, for the remaining draws
    diagonal_axis: np.ndarray | None = None  # the lab axis the movement's principal axis is turned onto (wide motions)


def _max_cycles(cfg: SyntheticConfig, samples: int) -> int:
    """A bound on the latent cycles of ``samples`` samples (twice the top frequency, plus some)."""
    return int(math.ceil(samples / cfg.rate * cfg.frequency_hz[1] * 2.0)) + 8


def _trial_draw(cfg: SyntheticConfig, part: _Participant, key: tuple[int, ...], total: int) -> _TrialDraw:
    # Everything drawn here depends only on this trajectory's key and length, so that adding or
    # removing other trials, groups or conditions leaves it unchanged.
    rng = _rng(cfg.seed, _TRAJECTORY, *key)
    cycles = _max_cycles(cfg, total)
    f_low = cfg.frequency_hz[0] * (1.0 + cfg.frequency_drift)
    f_high = max(cfg.frequency_hz[1] / (1.0 + cfg.frequency_drift), f_low)
    frequency = float(np.clip(part.frequency * math.exp(rng.normal(0.0, 0.05)), f_low, f_high))
    amplitude = float(np.clip(part.amplitude * math.exp(rng.normal(0.0, 0.05)), *cfg.amplitude_m))
    base = part.shape
    dwell = float(np.clip(base.dwell + rng.normal(0.0, 0.01), 0.0, cfg.dwell))
    h2 = base.h2 * (1.0 + rng.normal(0.0, 0.1))
    a2 = base.a2 + rng.normal(0.0, 0.05)
    h3 = base.h3 * (1.0 + rng.normal(0.0, 0.1))
    a3 = base.a3 + rng.normal(0.0, 0.05)
    total = abs(h2) + abs(h3)
    if total > cfg.harmonics:  # keep the trial within the configured harmonic content
        h2, h3 = h2 * cfg.harmonics / total, h3 * cfg.harmonics / total
    if h3 < -0.08:
        h3 = -0.08
    top = cfg.stroke_asymmetry * math.pi / 2.0
    asym = float(np.clip(base.asym + rng.normal(0.0, 0.02), -top, top))
    shape = _Shape(h2=h2, a2=a2, h3=h3, a3=a3, asym=asym, dwell=_dwell_coefficient(dwell)).normalise()
    jitter = part.period_jitter
    period_factors = np.clip(1.0 + jitter * rng.standard_normal(cycles), 1.0 - 3.0 * jitter, 1.0 + 3.0 * jitter)
    level = rng.uniform(0.5, 1.0) * cfg.amplitude_jitter * part.irregularity
    amplitude_factors = 1.0 + level * rng.uniform(-1.0, 1.0, cycles + 1)
    drift = _unit_noise(rng, total, cfg.rate, knot_s=8.0)
    phase0 = rng.uniform(0.0, _TWO_PI)
    share = float(np.clip(part.share + rng.normal(0.0, 0.01), cfg.principal_share[0] + 0.003, cfg.principal_share[1] - 0.002))
    tilt = Rotation.from_rotvec(rng.normal(0.0, math.radians(5.0), 3)).as_matrix()
    rotation = tilt @ part.rotation
    offset = part.station + rng.normal(0.0, 0.02, 3)
    centre_drift = rng.uniform(*cfg.centre_drift_m)
    noise = rng.uniform(*cfg.noise_m)
    return _TrialDraw(
        frequency, amplitude, shape, period_factors, amplitude_factors, drift, phase0, share, rotation, offset,
        centre_drift, noise, dwell, rng,
    )


# ---------------------------------------------------------------------------------------
# Latent phases: all sessions integrated together (rows: sessions, columns: participants).


def _integrate(
    omega: np.ndarray, period_factors: np.ndarray, phase0: np.ndarray, coupling: np.ndarray, rate: float
) -> np.ndarray:
    """Euler-integrate latent phases.

    Args:
        omega: ``[B, N, L]`` rad/s, drifting natural angular frequency.
        period_factors: ``[B, N, C]`` period factor of each latent cycle.
        phase0: ``[B, N]`` initial phases in [0, 2 pi).
        coupling: ``[B]`` Kuramoto coupling (rad/s) of each session.
    Returns:
        ``[B, N, L]`` unwrapped phases.
    """
    b, n, length = omega.shape
    speed_factors = 1.0 / period_factors
    last = speed_factors.shape[-1] - 1
    dt = 1.0 / rate
    k = coupling[:, None]
    phases = np.empty((b, n, length))
    phi = phase0.copy()
    rows = np.arange(b)[:, None]
    cols = np.arange(n)[None, :]
    for step in range(length):
        phases[:, :, step] = phi
        cycle = np.minimum((phi * (1.0 / _TWO_PI)).astype(np.int64), last)
        speed = omega[:, :, step] * speed_factors[rows, cols, cycle]
        cos, sin = np.cos(phi), np.sin(phi)
        # K Im(Z e^{-j phi_i}) with Z the mean field: K (mean sin * cos phi_i - mean cos * sin phi_i).
        pull = k * (sin.mean(1, keepdims=True) * cos - cos.mean(1, keepdims=True) * sin)
        phi = phi + np.maximum(speed + pull, 0.2 * speed) * dt
    return phases


# ---------------------------------------------------------------------------------------
# Wide motions: holds at the turning points, a stop, a change of tempo, a diagonal axis.


@dataclass
class _Motion:
    """The wide-motion nuisances of one trajectory, each at its neutral value when it is off."""

    turn_dwell_s: np.ndarray  # [R] hold at each successive turning point, seconds (empty: none)
    stop_s: float = 0.0  # one stop of this long (0: none) ...
    stop_at: float = 0.0  # ... at this fraction of the recording
    speed_factor: float = 1.0  # the tempo after the change (1: none) ...
    speed_start: float = 0.0  # ... whose ramp starts at this fraction of the recording ...
    speed_ramp_cycles: float = 0.0  # ... and lasts this many cycles
    diagonal_axes: str = ""  # "" or the lab axes the movement axis lies between ("xy", "xz", "yz", "xyz") ...
    diagonal_axis: np.ndarray | None = None  # ... and that axis (unit)


def _diagonal(rng: np.random.Generator) -> tuple[str, np.ndarray]:
    """A movement axis at 45 deg between two lab axes (2/3 of draws) or along a body diagonal,
    random signs, tilted by ``DIAGONAL_JITTER_DEG``: two or three lab components of similar size."""
    names = ("xy", "xz", "yz", "xyz")
    axes = names[int(rng.integers(0, 3))] if rng.uniform() < 2.0 / 3.0 else "xyz"
    axis = np.zeros(3)
    axis[["xyz".index(a) for a in axes]] = rng.choice([-1.0, 1.0], len(axes))
    tilt = Rotation.from_rotvec(rng.normal(0.0, math.radians(DIAGONAL_JITTER_DEG), 3)).as_matrix()
    axis = tilt @ (axis / np.linalg.norm(axis))
    return axes, axis / np.linalg.norm(axis)


def _speed_factor(rng: np.random.Generator, cfg: SyntheticConfig, frequency: float) -> float:
    """A tempo factor log-uniform in ``cfg.speed_change`` but at least ``SPEED_CHANGE_MARGIN`` away
    from 1 (where the range allows), inverted if the tempo ``frequency`` times it would leave
    ``frequency_hz`` (then clipped to it)."""
    low, high, margin = math.log(cfg.speed_change[0]), math.log(cfg.speed_change[1]), math.log1p(SPEED_CHANGE_MARGIN)
    pieces = [(a, b) for a, b in ((low, min(high, -margin)), (max(low, margin), high)) if b > a] or [(low, high)]
    ends = np.cumsum([b - a for a, b in pieces])
    u = rng.uniform(0.0, ends[-1])
    k = min(int(np.searchsorted(ends, u)), len(pieces) - 1)
    factor = math.exp(pieces[k][1] - (ends[k] - u))
    if not cfg.frequency_hz[0] <= frequency * factor <= cfg.frequency_hz[1]:
        factor = float(np.clip(1.0 / factor, *cfg.speed_change))
    return float(np.clip(factor, cfg.frequency_hz[0] / frequency, cfg.frequency_hz[1] / frequency))


def _motion(cfg: SyntheticConfig, key: tuple[int, ...], frequency: float, samples: int) -> _Motion:
    """The nuisances of trajectory ``key`` (base tempo ``frequency`` Hz, ``samples`` long), each
    from its own generator ``(seed, _MOTION, nuisance, *key)``; whether one applies is its first
    draw, so a trajectory's values do not depend on the probabilities."""
    def rng(nuisance: int) -> np.random.Generator:
        return _rng(cfg.seed, _MOTION, nuisance, *key)

    motion = _Motion(turn_dwell_s=np.zeros(0))
    r = rng(_TURN_DWELL)
    if r.uniform() < cfg.turn_dwell_probability:
        reversals = 2 * _max_cycles(cfg, samples)  # each hold at most a stroke's duration (half a period)
        dwell = r.uniform(*cfg.turn_dwell_s) * r.uniform(0.8, 1.2, reversals)
        motion.turn_dwell_s = np.minimum(dwell, 0.5 / frequency)
    r = rng(_STOP)
    if r.uniform() < cfg.stop_probability:
        motion.stop_s, motion.stop_at = float(r.uniform(*cfg.stop_s)), float(r.uniform(0.15, 0.7))
    r = rng(_SPEED_CHANGE)
    if r.uniform() < cfg.speed_change_probability:
        motion.speed_factor = _speed_factor(r, cfg, frequency)
        motion.speed_start, motion.speed_ramp_cycles = float(r.uniform(0.2, 0.6)), float(r.uniform(2.0, 4.0))
    r = rng(_DIAGONAL)
    if r.uniform() < cfg.diagonal_probability:
        motion.diagonal_axes, motion.diagonal_axis = _diagonal(r)
    return motion


def _turning_phases(shape: _Shape) -> np.ndarray:
    """The latent phases in [0, 2 pi) of the outward (maximum) and return (minimum) turning points."""
    phi = np.linspace(0.0, _TWO_PI, 4096, endpoint=False)
    primary = shape.primary(shape.stroke_phase(phi))
    return phi[[int(np.argmax(primary)), int(np.argmin(primary))]]


def _sped(phase: np.ndarray, start: int, ramp: float, factor: float) -> np.ndarray:
    """``phase [T]`` with its increments times a factor that ramps (smoothstep) from 1 at sample
    ``start`` to ``factor`` ``ramp`` samples later."""
    u = np.clip((np.arange(1, len(phase)) - start) / max(ramp, 1.0), 0.0, 1.0)
    speed = 1.0 + (factor - 1.0) * u * u * (3.0 - 2.0 * u)
    return phase[0] + np.concatenate([[0.0], np.cumsum(np.diff(phase) * speed)])


def _held(n: int, at: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """Source sample of each of ``n`` samples when sample ``at[k]`` is held ``extra[k]`` samples
    longer (everything after it comes later; cut at ``n``)."""
    repeats = np.ones(n, dtype=np.int64)
    np.add.at(repeats, at, extra)
    return np.repeat(np.arange(n), repeats)[:n]


def _turn_samples(phase: np.ndarray, count: int, shape: _Shape) -> np.ndarray:
    """The first sample at or past each of the first ``count`` turning points of ``phase [T]``."""
    cycles = _TWO_PI * np.arange(math.floor(phase[0] / _TWO_PI), math.ceil(phase[-1] / _TWO_PI) + 1)
    turns = np.sort((_turning_phases(shape)[None, :] + cycles[:, None]).ravel())
    return np.searchsorted(phase, turns[(turns > phase[0]) & (turns < phase[-1])][:count])


def _turn_holds(phase: np.ndarray, dwell_s: np.ndarray, shape: _Shape, rate: float) -> np.ndarray:
    """Source sample of each sample of ``phase [T]`` held at its successive turning points for
    ``dwell_s`` seconds each."""
    at = _turn_samples(phase, len(dwell_s), shape)
    return _held(len(phase), at, np.round(dwell_s[: len(at)] * rate).astype(np.int64))


def _moved(phase: np.ndarray, motion: _Motion, shape: _Shape, rate: float) -> tuple[np.ndarray, dict]:
    """The latent phase ``[T]`` with the motion's change of tempo, holds at the turning points and
    stop (the phase stays put: the hand is still), and the condition tags of ``Trajectory.extra``;
    sample ranges are ``[start, length]`` in the final recording. Every nuisance off: ``phase``."""
    n = len(phase)
    tags = {"turn_dwell_s": float(motion.turn_dwell_s.mean()) if len(motion.turn_dwell_s) else 0.0, "stops": [],
            "speed_change": motion.speed_factor, "speed_change_samples": [], "diagonal": bool(motion.diagonal_axes),
            "diagonal_axes": motion.diagonal_axes}
    if not (motion.speed_factor != 1.0 or len(motion.turn_dwell_s) or motion.stop_s):
        return phase, tags
    ramp_ends = []
    if motion.speed_factor != 1.0:  # its start a fraction of what the holds leave in the recording
        seen = _turn_holds(phase, motion.turn_dwell_s, shape, rate)[-1] + 1 if len(motion.turn_dwell_s) else n
        start = int(motion.speed_start * seen)
        ramp = motion.speed_ramp_cycles * _TWO_PI * (n - 1) / (phase[-1] - phase[0])
        phase = _sped(phase, start, ramp, motion.speed_factor)
        ramp_ends = [start, min(int(start + ramp), n - 1)]
    source = _turn_holds(phase, motion.turn_dwell_s, shape, rate) if len(motion.turn_dwell_s) else np.arange(n)
    if motion.stop_s:  # at a fraction of the final recording, wherever the stroke is then
        stop, length = int(motion.stop_at * n), int(round(motion.stop_s * rate))
        source = source[_held(n, np.array([stop]), np.array([length]))]
        tags["stops"] = [[stop, min(length + 1, n - stop)]]
    if ramp_ends and ramp_ends[0] <= source[-1]:
        first, last = (int(np.searchsorted(source, s)) for s in ramp_ends)
        tags["speed_change_samples"] = [first, last - first]
    elif ramp_ends:  # pushed out of the recording by the holds
        tags["speed_change"] = 1.0
    if len(motion.turn_dwell_s):
        turns = _turn_samples(phase, len(motion.turn_dwell_s), shape)
        turns = turns[turns < source[-1]]  # those the recording reaches
        held = np.bincount(source, minlength=n)[turns] - 1
        tags["turn_dwell_s"] = float(held.mean()) / rate if len(held) else 0.0
    return phase[source], tags


def _aligned(rotation: np.ndarray, direction: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """``rotation`` turned by the smallest rotation that takes the unit ``direction`` (the movement's
    principal axis in the lab) onto ``axis`` or ``-axis``, whichever is nearer (the sign is the
    recording's convention)."""
    a = direction
    b = axis if a @ axis >= 0 else -axis
    v, c = np.cross(a, b), float(a @ b)
    cross = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return (np.eye(3) + cross + cross @ cross / (1.0 + c)) @ rotation


# ---------------------------------------------------------------------------------------
# Positions.


def _gaps(rng: np.random.Generator, cfg: SyntheticConfig, n: int) -> list[tuple[int, int]]:
    """1-4 non-overlapping occlusions of ``gap_s`` seconds, away from the first and last second."""
    draw = rng.uniform()
    count = int(rng.integers(1, 5))
    if draw >= cfg.gap_trial_fraction:
        return []
    low = max(1, int(math.ceil(cfg.gap_s[0] * cfg.rate - 1e-9)))
    high = max(low, int(math.floor(cfg.gap_s[1] * cfg.rate + 1e-9)))
    margin = int(round(cfg.rate))
    usable = n - 2 * margin
    segment = usable // count
    gaps = []
    for i in range(count):
        length = int(rng.integers(low, high + 1))
        room = segment - length - 1
        if room <= 0:
            continue
        start = margin + i * segment + int(rng.integers(0, room))
        gaps.append((start, length))
    return gaps


def _compose(primary, secondary, wander, noise, phase, amplitude: float, target: float):
    """Local-frame positions ``[T, 3]``: ``[primary, 0, 0] + c secondary + wander + noise``.

    ``c`` puts PC1's share of the variance at ``target``. The tilt of PC1 towards the
    secondary component and the noise make the amplitude measured along PC1 differ from that
    along x: the movement is rescaled so that the median half peak-to-peak per cycle along PC1
    is ``amplitude``, and ``c`` solved again. A centre drift that alone would hold PC1 under
    ``target`` (a large drift of a small movement) has its off-axis part shrunk. Returns
    (positions, share, largest centre displacement).
    """
    for attempt in range(3):
        base = wander + noise
        base[:, 0] += primary
        for _ in range(30):
            centred = base - base.mean(0)
            if _share(centred.T @ centred) > target + 0.002:
                break
            wander = wander * np.array([1.0, 0.8, 0.8])  # shrink the off-axis part only
            base = wander + noise
            base[:, 0] += primary
        scale, share = _secondary_scale(base, secondary, target)
        local = base + scale * secondary
        if attempt == 2:
            break
        centred = local - local.mean(0)
        pc1 = np.linalg.eigh(centred.T @ centred)[1][:, -1]
        factor = amplitude / _cycle_half_range(centred @ pc1, phase)
        primary = primary * factor
        secondary = secondary * factor
    return local, share, float(np.linalg.norm(wander, axis=1).max())


def _positions(cfg: SyntheticConfig, part: _Participant, draw: _TrialDraw, phase: np.ndarray):
    rng = draw.rng
    n = len(phase)
    shape = draw.shape
    psi = shape.stroke_phase(phase)
    amplitude = draw.amplitude * _cycle_interp(draw.amplitude_factors, phase)
    primary = amplitude * shape.primary(psi)
    secondary_y = amplitude * (part.ellipse * np.sin(psi + part.sec_phase) + (1.0 - part.ellipse) * np.cos(2.0 * psi + part.sec_phase))
    secondary_z = amplitude * part.z_weight * np.sin(psi + part.z_phase)
    knot_s = max(10.0, n / cfg.rate / 3.0)
    wander = _smooth_noise(rng, n, cfg.rate, knot_s, 3)
    wander -= wander[0]
    peak = np.linalg.norm(wander, axis=1).max()
    wander = wander / peak * draw.centre_drift if peak > 0 else wander
    noise = rng.standard_normal((n, 3)) * draw.noise
    secondary = np.zeros((n, 3))
    secondary[:, 1] = secondary_y
    secondary[:, 2] = secondary_z
    local, share, drift = _compose(primary, secondary, wander, noise, phase, draw.amplitude, draw.share)
    # Keep latent phase 0 at the maximum along +PC1 (sign convention of phase_rl.signal.calibration:
    # the largest-magnitude component of PC1 is positive): if PC1 points along -x, mirror the movement
    # (-R, a reflection: the mirror image of a plausible movement is one too, e.g. the other hand).
    rotation = draw.rotation
    centred = local - local.mean(0)
    if draw.diagonal_axis is not None:  # the movement's principal axis onto the drawn diagonal
        rotation = _aligned(rotation, rotation @ np.linalg.eigh(centred.T @ centred)[1][:, -1], draw.diagonal_axis)
    pc1 = np.linalg.eigh(centred.T @ centred)[1][:, -1] @ rotation.T
    pc1 = pc1 * np.sign(pc1[np.argmax(np.abs(pc1))])
    if pc1 @ rotation[:, 0] < 0:
        rotation = -rotation
    positions = local @ rotation.T + draw.offset
    gaps = _gaps(rng, cfg, n)
    for start, length in gaps:
        positions[start : start + length] = np.nan
    return positions, rotation[:, 0], share, drift, gaps


def _sessions(cfg: SyntheticConfig, burn: int) -> list[tuple[int, str, int, _Session]]:
    """(group, condition, trial, session) of every session, in the order of ``generate``: its
    duration, coupling and shared tempo drift, drawn from the session's own seed."""
    rate = float(cfg.rate)
    sessions: list[tuple[int, str, int, _Session]] = []
    for g in range(cfg.groups):
        for name in cfg.conditions:
            coupled = _is_coupled(name)
            for t in range(cfg.trials):
                rng = _rng(cfg.seed, _SESSION, g, _condition_key(name), t)
                samples = int(round(rng.uniform(*cfg.duration_s) * rate))
                tempo_drift = _unit_noise(rng, burn + samples, rate, knot_s=8.0)
                tempo_factor = math.exp(rng.normal(0.0, 0.05))
                sessions.append((g, name, t, _Session(samples, coupled, tempo_drift, tempo_factor)))
    return sessions


def _natural_frequencies(cfg: SyntheticConfig, irregularity: np.ndarray, session: _Session,
                         row_draws: list[_TrialDraw]) -> tuple[np.ndarray, float]:
    """The drifting natural angular frequencies (rad/s) of a session's participants, ``[P, L]``,
    and its coupling K: in a coupled session each participant's tempo and drift are pulled
    towards the group's (``tempo_consensus``); ``irregularity [P]`` scales each one's drift."""
    freq = np.array([d.frequency for d in row_draws])
    drift = np.stack([d.drift for d in row_draws])
    coupling = 0.0
    if session.coupled:
        w = cfg.tempo_consensus
        tempo = math.exp(np.log(freq).mean()) * session.tempo_factor
        tempo = float(np.clip(tempo, cfg.frequency_hz[0] * (1 + cfg.frequency_drift), cfg.frequency_hz[1] / (1 + cfg.frequency_drift)))
        freq = tempo**w * freq ** (1.0 - w)
        drift = w * session.tempo_drift[None, :] + (1.0 - w) * drift
        coupling = cfg.coupling
    drift = drift * irregularity[:, None]
    return _TWO_PI * freq[:, None] * (1.0 + cfg.frequency_drift * drift), coupling


@dataclass
class _LatentInputs:
    """What the latent phases of all sessions are integrated from (rows: sessions, columns:
    participants; see :func:`_integrate`), and each trajectory's draws."""

    omega: np.ndarray  # [B, P, L] rad/s, held at its last value past a session's end
    period: np.ndarray  # [B, P, C] period factor of each latent cycle
    phase0: np.ndarray  # [B, P]
    coupling: np.ndarray  # [B]
    draws: list[list[_TrialDraw]]


def _latent_inputs(cfg: SyntheticConfig, parts: dict, sessions: list, burn: int) -> _LatentInputs:
    """Draw every trajectory (:func:`_trial_draw`) and lay out the integration's inputs."""
    n_p = cfg.participants
    length = burn + max(s.samples for *_, s in sessions)
    cycles = _max_cycles(cfg, length)
    b = len(sessions)
    omega = np.empty((b, n_p, length))
    period = np.ones((b, n_p, cycles))
    phase0 = np.empty((b, n_p))
    coupling = np.zeros(b)
    draws: list[list[_TrialDraw]] = []
    for row, (g, name, t, session) in enumerate(sessions):
        total = burn + session.samples
        row_draws = [_trial_draw(cfg, parts[g, p], (g, p, _condition_key(name), t), total) for p in range(n_p)]
        draws.append(row_draws)
        irregularity = np.array([parts[g, p].irregularity for p in range(n_p)])
        rad, coupling[row] = _natural_frequencies(cfg, irregularity, session, row_draws)
        omega[row, :, :total] = rad
        omega[row, :, total:] = rad[:, -1:]
        own = _max_cycles(cfg, total)
        period[row, :, :own] = np.stack([d.period_factors for d in row_draws])
        phase0[row] = [d.phase0 for d in row_draws]
    return _LatentInputs(omega, period, phase0, coupling, draws)


def _trajectory(cfg: SyntheticConfig, part: _Participant, draw: _TrialDraw, session: _Session, phase: np.ndarray,
                base_omega: np.ndarray, coupling: float, key: tuple[int, int, str, int]) -> Trajectory:
    """The recorded trajectory of latent ``phase [T]`` (``base_omega [T]``: its natural angular
    frequency), with the ground truth it was drawn with in ``extra``; ``key``: (group,
    participant, condition, trial), 0-based but the condition's name."""
    g, p, name, t = key
    rate = float(cfg.rate)
    motion = _motion(cfg, (g, p, _condition_key(name), t), draw.frequency, len(phase))
    phase, tags = _moved(phase, motion, draw.shape, rate)
    if motion.diagonal_axis is not None:
        draw = replace(draw, diagonal_axis=motion.diagonal_axis)
    positions, axis, share, drift_m, gaps = _positions(cfg, part, draw, phase)
    seconds = (session.samples - 1) / rate
    extra = {
        "latent_phase": phase,
        "frequency_hz": float((phase[-1] - phase[0]) / (_TWO_PI * seconds)),
        "base_frequency_hz": float(base_omega.mean() / _TWO_PI),
        "amplitude_m": draw.amplitude,
        "amplitude_mm_pp": 2000.0 * draw.amplitude,  # amplitude_m is half the peak-to-peak range
        "period_jitter": part.period_jitter,
        "harmonics": [draw.shape.h2, draw.shape.h3],
        "stroke_asymmetry": draw.shape.asym * 2.0 / math.pi,
        "dwell": draw.dwell_fraction,
        "principal_share": share,
        "noise_m": draw.noise,
        "centre_drift_m": drift_m,
        "offset_m": draw.offset.tolist(),
        "axis": axis.tolist(),
        "coupled": session.coupled,
        "coupling": float(coupling),
        "gaps": [[s, n] for s, n in gaps],
        **tags,
    }
    return Trajectory(
        positions=positions,
        rate=rate,
        group=g + 1,
        participant=p + 1,
        condition=name,
        trial=t + 1,
        source="synthetic",
        marker="finger",
        extra=extra,
    )


def stroke_waveforms(cfg: SyntheticConfig, group: int, count: int, samples: int = 1024) -> np.ndarray:
    """``[count, 2, samples]``: the waveform of participants 1..``count`` of ``group`` (1-based)
    on the latent-phase grid ``2 pi k / samples``: row 0 the primary component ``g(psi(phi))``
    (half peak-to-peak 1, maximum at phi = 0), row 1 the ellipse component ``sin psi(phi)``.

    The participants' persistent traits (harmonics, stroke asymmetry, dwell) as ``generate``
    draws them, without a trial's variations: the human-like strokes that the closed loop's
    motion synthesis can drive with the oscillators' phases.
    """
    phi = np.linspace(0.0, _TWO_PI, samples, endpoint=False)
    rows = []
    for p in range(count):
        base = _participant(cfg, group - 1, p).shape
        shape = _Shape(h2=base.h2, a2=base.a2, h3=base.h3, a3=base.a3, asym=base.asym,
                       dwell=_dwell_coefficient(base.dwell)).normalise()
        psi = shape.stroke_phase(phi)
        rows.append(np.stack([shape.primary(psi), np.sin(psi)]))
    return np.stack(rows)


def generate(cfg: SyntheticConfig | None = None) -> list[Trajectory]:
    """The synthetic protocol dataset, deterministic from ``cfg.seed``.

    Order: group, participant, condition (as listed), trial. ``extra`` of each trajectory holds
    ``latent_phase`` ``[T]`` (unwrapped radians, 0 mod 2 pi at the outward reversal along
    +PC1) and the ground-truth parameters it was drawn with.
    """
    cfg = cfg if cfg is not None else SyntheticConfig()
    check_config(cfg)
    rate = float(cfg.rate)
    burn = int(round(BURN_IN_S * rate))
    n_p = cfg.participants
    parts = {(g, p): _participant(cfg, g, p) for g in range(cfg.groups) for p in range(n_p)}
    sessions = _sessions(cfg, burn)
    latent = _latent_inputs(cfg, parts, sessions, burn)
    phases = _integrate(latent.omega, latent.period, latent.phase0, latent.coupling, rate)

    by_key = {}
    for row, (g, name, t, session) in enumerate(sessions):
        for p in range(n_p):
            phase = phases[row, p, burn : burn + session.samples]
            phase = phase - _TWO_PI * math.floor(phase[0] / _TWO_PI)
            base_omega = latent.omega[row, p, burn : burn + session.samples]
            by_key[g, p, cfg.conditions.index(name), t] = _trajectory(
                cfg, parts[g, p], latent.draws[row][p], session, phase, base_omega, latent.coupling[row], (g, p, name, t))
    return [by_key[key] for key in sorted(by_key)]
