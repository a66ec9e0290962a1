"""Estimator features, one sample at a time: calibrated position and velocity.

One implementation serves every caller: the supervised dataset, the online evaluation,
``OnlinePhaseEstimator`` and the env's ``PhaseEstimator`` transform all advance the same
:class:`FeatureState` with :func:`feature_step`; :func:`features_offline` is that step in a
loop over time. That is what rules out training/serving skew.

Two scalings (``FeatureConfig.scale``):

* ``"none"`` — the paper: features are the calibrated position (m) and velocity (m/s); the
  min-max :class:`Normaliser` fitted on train+val does the rest.
* ``"adaptive"`` — phase_rl's default, causal adaptive calibration on top of the buffer's:
  a running centre (two cascaded exponential averages, time constant ``time_constant_s``,
  so little of the oscillation leaks into it), a running principal axis (exponential
  covariance, one power-iteration step per sample, which never flips its sign: the
  orientation is the calibration's, chosen once, before the first output), and running RMS
  amplitudes of position and of velocity.
  Position and velocity are expressed in the running frame (axis on +x) and divided by
  their amplitudes, like a phase portrait. This makes the features invariant to a
  person's amplitude and frequency, and removes centre drift and the centre and axis
  errors of a short calibration buffer.

  The running statistics start from the calibration, worth as many samples as its buffer
  had, and at least ``MIN_EVIDENCE`` (:meth:`FeatureState.calibrated_by`); the mean squares of
  position and velocity start from the buffer's own with ``buffer_statistics``, from the
  priors after buffers of up to ``MIN_EVIDENCE`` samples (:func:`running_start`), and from the
  priors always after a whole-trajectory calibration. Each sample is averaged in with weight
  ``max(alpha, 1 / evidence)`` (the centre's second stage ``max(alpha, 2 / evidence)``),
  ``evidence`` counting the buffer's samples and those seen since. So after a buffer of
  l = 3 samples the centre is the plain mean of everything seen (right after one cycle)
  instead of relaxing from the 3-sample centre over seconds, while after a buffer of two
  time constants or more, or a whole-trajectory calibration, the weights are the
  exponential average's from the start.

  The running mean still averages partial cycles for a while after a short buffer. With
  ``handover_s`` set (20 s, the shipped estimator's and this dataclass's default) the
  centre the features are taken around (:func:`running_centre`) is, once a whole cycle has
  been seen, the mean over the last whole cycle, which is the centre of any periodic
  stroke, symmetric or not; it hands over to the running mean linearly as the evidence
  grows to ``handover_s`` seconds. With ``drift_gate`` (and ``handover_s``) the whole-cycle
  centre serves for the rest of the stream wherever the running mean lags it, as it does
  behind a drifting centre (:func:`drift_gate`). With ``cycle_timing: turns`` the whole cycles
  are timed at the stroke's turns, which need no centre (:func:`_turned`), not at crossings
  around the centre, which a centre far behind a drift stops.

  With ``half_cycle_centre`` (and ``handover_s``), after a buffer shorter than
  ``HALF_CYCLE_BUFFER_S``, the centre and the position amplitude are, from the second
  turning point until the first whole cycle has been timed, those of the half cycle between
  the first two turning points (:func:`half_cycle`): half a cycle to a cycle earlier than the
  whole cycle's, and right for a stroke symmetric in time about its turning points.

  With ``harmonic_centre`` (and ``half_cycle_centre``), after a buffer of at most
  ``MIN_EVIDENCE`` samples (fading out by ``HARMONIC_BUFFER_S``), the position the network
  sees is taken, until the second turning point, around the centre and in units of the
  amplitude of a harmonic oscillation fitted to everything seen since the stream's start
  (:func:`harmonic_fit`), where the stroke is one: the running mean is then still the mean
  of a partial stroke, far from its centre. The running statistics keep their own centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

from phase_rl.signal.calibration import rotation_onto_x
from phase_rl.signal.config import SCALES, FeatureConfig, Scale  # noqa: F401 (re-exported)

FEATURE_DIM = 6
UNCALIBRATED_EVIDENCE = 1e9  # no calibration buffer (or a whole trajectory): plain exponential averages
MIN_EVIDENCE = 10.0  # the priors of amplitude and frequency count for at least this many samples


@dataclass
class FeatureState:
    """Per-trajectory streaming state; every tensor has the batch shape ``[...]`` in front."""

    last_position: torch.Tensor  # [..., 3] last valid calibrated position
    gap: torch.Tensor  # [...] samples since the last valid one (0 before the first)
    frame: torch.Tensor  # [..., 3, 3] the buffer calibration's rotation (lab -> calibrated)
    centre: torch.Tensor  # [..., 3] running centre, first stage
    centre2: torch.Tensor  # [..., 3] running centre, second stage
    covariance: torch.Tensor  # [..., 3, 3] running covariance around the centre
    axis: torch.Tensor  # [..., 3] running principal axis (unit, calibrated frame)
    mean_square: torch.Tensor  # [...] running mean squared distance to the centre
    velocity_square: torch.Tensor  # [...] running mean squared velocity
    evidence: torch.Tensor  # [...] samples the running statistics stand for (buffer + seen since)
    # the whole-cycle centre (all kept at 0 while handover_s is not set);
    # floats, not bools, for export
    half: torch.Tensor  # [..., 4] sum of the positions since the last crossing, and their number
    last_half: torch.Tensor  # [..., 4] the same over the half cycle before (number 0: none)
    cycle: torch.Tensor  # [..., 4] mean over the last whole cycle (two half cycles), and 1 once there is one
    # +1 / -1: above / below the centre by CYCLE_LEVEL at last (cycle_timing "crossings"), or rising /
    # falling since the last turn ("turns"); 0: not yet
    side: torch.Tensor  # [...]
    since_turn: torch.Tensor  # [..., 2] the highest and lowest position on the running axis since the last turn
    # the drift gate (drift_gate), set at each whole cycle: 1 where the running mean lags it, 0 else
    drift_gate: torch.Tensor  # [...]
    # the first cycle's turning points on the running axis (kept at 0 unless half_cycle_centre is set)
    # [..., 10] the highest and lowest sample (position, projection); the first sample's projection,
    # and the evidence before it (what the calibration stood for)
    extremes: torch.Tensor
    turns: torch.Tensor  # [..., 3] 1 once: a sample seen, the highest turned back from, the lowest turned back from
    since: torch.Tensor  # [..., 10] since the highest, then since the lowest sample: sum of positions, of |p|^2, number
    # the harmonic fits since the stream's start (kept at 0 unless harmonic_centre is set), [..., 45]:
    # samples seen, 1 once a gap ended them, the evidence before the first sample (what the
    # calibration stood for); then per coordinate the first sample, the last one less it, its first
    # and second integrals, and the normal equations (6 sums of regressor products, 3 of regressor x
    # target, and the sum of the target's squares); float64 whatever the state's dtype: the normal
    # equations of t, W and t^2 / 2 are ill-conditioned, and in float32 the fit would be rounding
    harmonic: torch.Tensor

    @classmethod
    def initial(cls, batch_shape, config: FeatureConfig, dtype=torch.float32, device=None,
                calibration_samples=None) -> "FeatureState":
        """The state before the first sample, after a calibration fitted on ``calibration_samples``
        (int or ``[...]``; None: on the whole trajectory, or none)."""
        batch_shape = tuple(batch_shape)
        a2 = config.prior_amplitude_m**2 / 2
        w2 = (2 * math.pi * config.prior_frequency_hz) ** 2
        e_x = torch.zeros(*batch_shape, 3, dtype=dtype, device=device)
        e_x[..., 0] = 1.0
        prior = torch.diag(torch.tensor([a2, 0.01 * a2, 0.01 * a2], dtype=dtype, device=device))
        return cls(
            last_position=torch.zeros(*batch_shape, 3, dtype=dtype, device=device),
            gap=torch.zeros(batch_shape, dtype=torch.long, device=device),
            frame=torch.eye(3, dtype=dtype, device=device).expand(*batch_shape, 3, 3).clone(),
            centre=torch.zeros(*batch_shape, 3, dtype=dtype, device=device),
            centre2=torch.zeros(*batch_shape, 3, dtype=dtype, device=device),
            covariance=prior.expand(*batch_shape, 3, 3).clone(),
            axis=e_x,
            mean_square=torch.full(batch_shape, a2, dtype=dtype, device=device),
            velocity_square=torch.full(batch_shape, a2 * w2, dtype=dtype, device=device),
            evidence=_evidence(calibration_samples, batch_shape, dtype, device),
            half=torch.zeros(*batch_shape, 4, dtype=dtype, device=device),
            last_half=torch.zeros(*batch_shape, 4, dtype=dtype, device=device),
            cycle=torch.zeros(*batch_shape, 4, dtype=dtype, device=device),
            side=torch.zeros(batch_shape, dtype=dtype, device=device),
            since_turn=torch.zeros(*batch_shape, 2, dtype=dtype, device=device),
            drift_gate=torch.zeros(batch_shape, dtype=dtype, device=device),
            extremes=torch.zeros(*batch_shape, 10, dtype=dtype, device=device),
            turns=torch.zeros(*batch_shape, 3, dtype=dtype, device=device),
            since=torch.zeros(*batch_shape, 10, dtype=dtype, device=device),
            harmonic=torch.zeros(*batch_shape, 45, dtype=torch.float64, device=device),
        )

    def calibrated_by(self, rotation: torch.Tensor, samples, start: torch.Tensor | None = None) -> None:
        """Start from a calibration: its rotation ``[..., 3, 3]`` (lab -> calibrated), the
        number of samples it was fitted on (an int, ``[...]``, or None for a whole trajectory)
        and, from its buffer, the mean squares of position and velocity the running statistics
        start from (``start [..., 2]``, :func:`running_start`; None: the priors)."""
        self.frame = rotation.to(self.frame).expand_as(self.frame).clone()
        self.evidence = _evidence(samples, self.evidence.shape, self.evidence.dtype, self.evidence.device)
        if start is not None:
            self.start_running(start)

    def start_running(self, start: torch.Tensor, where: torch.Tensor | None = None) -> None:
        """The running mean squares of position and velocity from ``start [..., 2]``
        (:func:`running_start`) where ``where [...]`` is True (None: everywhere), before any
        sample: the running covariance keeps the prior's shape (the buffer's axis on +x) at the
        buffer's size."""
        start = start.to(self.mean_square).expand(*self.mean_square.shape, 2)
        if where is not None:
            start = torch.where(where.unsqueeze(-1), start, torch.stack([self.mean_square, self.velocity_square], -1))
        scale = start[..., 0] / self.mean_square
        self.covariance = self.covariance * scale.unsqueeze(-1).unsqueeze(-1)
        self.mean_square, self.velocity_square = start[..., 0].clone(), start[..., 1].clone()

    def reset_where(self, mask: torch.Tensor, config: FeatureConfig, calibration_samples=None) -> None:
        """Reset, in place, the entries where ``mask [...]`` is True."""
        fresh = FeatureState.initial(mask.shape, config, self.last_position.dtype, self.last_position.device,
                                     calibration_samples)
        self.update_where(mask, fresh)

    def update_where(self, mask: torch.Tensor, other: "FeatureState") -> None:
        """Take, in place, ``other``'s state for the entries where ``mask [...]`` is True."""
        for f in fields(self):
            old, new = getattr(self, f.name), getattr(other, f.name)
            m = mask.reshape(mask.shape + (1,) * (old.dim() - mask.dim()))
            setattr(self, f.name, torch.where(m, new, old))


def _evidence(calibration_samples, shape, dtype, device) -> torch.Tensor:
    """``[shape]``: what the running statistics stand for before the first sample."""
    if calibration_samples is None:
        return torch.full(shape, UNCALIBRATED_EVIDENCE, dtype=dtype, device=device)
    samples = torch.as_tensor(calibration_samples, dtype=dtype, device=device)
    return samples.clamp(min=MIN_EVIDENCE).expand(shape).clone()


BUFFER_STATISTICS_S = 1.0  # after a calibration buffer this long or longer, the running amplitudes start from its own
SMALLEST_MEAN_SQUARE = 1e-12  # m^2 and m^2/s^2: a still, noiseless buffer's, so that nothing is divided by 0


def buffer_statistics(calibrated: torch.Tensor) -> torch.Tensor:
    """``[..., 4]`` of a calibrated buffer ``[..., l, 3]`` (centred by its own calibration; NaN = not
    measured): the mean squared distance from the centre (m^2), the mean squared step between
    consecutive measured samples (m^2 per sample^2), and the number of samples and of steps they
    are over (:func:`running_start` takes them)."""
    measured = torch.isfinite(calibrated).all(-1)
    filled = torch.where(measured.unsqueeze(-1), calibrated, torch.zeros_like(calibrated))
    pairs = measured[..., 1:] & measured[..., :-1]
    squares = (filled**2).sum(-1).sum(-1)
    steps = (((filled[..., 1:, :] - filled[..., :-1, :]) ** 2).sum(-1) * pairs).sum(-1)
    counts = torch.stack([measured.sum(-1), pairs.sum(-1)], -1).to(calibrated.dtype)
    return torch.cat([torch.stack([squares, steps], -1) / counts.clamp(min=1.0), counts], -1)


def running_start(statistics: torch.Tensor, samples, rate: float, config: FeatureConfig) -> torch.Tensor | None:
    """The mean squares of position (m^2) and velocity (m^2/s^2) ``[..., 2]`` the adaptive features'
    running statistics start from after a calibration buffer of ``samples`` (an int or ``[...]``) with these
    :func:`buffer_statistics` ``[..., 4]``: the buffer's own, blended with the priors' by a weight
    rising from 0 after ``MIN_EVIDENCE`` samples to 1 after ``BUFFER_STATISTICS_S`` (a shorter
    buffer sees too little of a cycle; a statistic of fewer than two samples or of no step is the
    prior's). None (the priors) unless ``config.buffer_statistics`` with ``adaptive`` features."""
    if not config.buffer_statistics or config.scale != "adaptive":
        return None
    statistics = statistics.to(torch.float64)
    device = statistics.device
    own = statistics[..., :2] * torch.tensor([1.0, rate * rate], dtype=torch.float64, device=device)
    a2 = config.prior_amplitude_m**2 / 2
    prior = torch.tensor([a2, a2 * (2 * math.pi * config.prior_frequency_hz) ** 2], dtype=torch.float64, device=device)
    enough = statistics[..., 2:] >= torch.tensor([2.0, 1.0], dtype=torch.float64, device=device)
    length = torch.as_tensor(samples, dtype=torch.float64, device=device).unsqueeze(-1)
    weight = 1.0 - _short_buffer_weight(length, BUFFER_STATISTICS_S * rate)
    return (prior + weight * enough * (own - prior)).clamp(min=SMALLEST_MEAN_SQUARE)


def running_centre(state: FeatureState, rate: float, config: FeatureConfig, with_half_cycle: bool = True) -> torch.Tensor:
    """The centre ``[..., 3]`` the adaptive features are taken around.

    The running mean (``centre2``) averages partial cycles at first: after a short buffer it
    is off by ~0.2 amplitudes for seconds. The mean over a whole cycle is the centre of any
    periodic stroke, so once a cycle has been seen the centre starts there and hands over to
    the running mean linearly as the evidence grows to ``handover_s`` (none after a longer
    buffer or a whole-trajectory calibration); with ``drift_gate`` the whole cycle's weight is at
    least the gate's (:func:`drift_gate`), after a buffer only. With ``half_cycle_centre`` (and
    ``with_half_cycle``) the running mean gives way, before the first whole cycle, to the mean of
    the half cycle between the turning points (:func:`half_cycle`).
    """
    if config.handover_s is None:
        return state.centre2
    evidence = state.evidence.unsqueeze(-1)
    weight = (1.0 - evidence / (config.handover_s * rate)).clamp(min=0.0)
    if config.drift_gate:
        weight = torch.maximum(weight, state.drift_gate.unsqueeze(-1))
    weight = weight * (evidence < UNCALIBRATED_EVIDENCE) * state.cycle[..., 3:]
    base = state.centre2
    if config.half_cycle_centre and with_half_cycle:
        weight_half, mean, _ = half_cycle(state, rate)
        base = base + weight_half * (mean - base)
    return base + weight * (state.cycle[..., :3] - base)


def _short_buffer_weight(buffer_evidence: torch.Tensor, longest: float) -> torch.Tensor:
    """1 after a calibration worth up to ``MIN_EVIDENCE`` samples, falling linearly to 0 at
    ``longest`` samples: how much a first-cycle option stands in for the buffer's own mean."""
    return ((longest - buffer_evidence) / (longest - MIN_EVIDENCE)).clamp(0.0, 1.0)


def half_cycle(state: FeatureState, rate: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(weight ``[..., 1]``, centre ``[..., 3]``, amplitude ``[..., 1]``) of the half cycle
    between the first two turning points, the samples from the one extreme to the other.

    For a stroke symmetric in time about its turning points, asymmetric in shape or not (a
    flat end, a sharp other end), that half cycle has the whole cycle's mean along the axis
    and its mean square, known half a cycle to a cycle before a whole one has been timed. The
    weight is 1 after a buffer of up to ``MIN_EVIDENCE`` samples, falling to 0 after one of
    ``HALF_CYCLE_BUFFER_S`` (whose own mean is then the better start), from the second turn
    until the first whole cycle has been timed, and 0 before.
    """
    turned = state.turns[..., 1:2] * state.turns[..., 2:3] * (1.0 - state.cycle[..., 3:])
    short = _short_buffer_weight(state.extremes[..., 9:], HALF_CYCLE_BUFFER_S * rate)
    highest, lowest = state.extremes[..., :3], state.extremes[..., 4:7]
    from_high, from_low = state.since[..., :5], state.since[..., 5:]
    high_first = from_high[..., 4:] >= from_low[..., 4:]
    # the samples from the earlier extreme up to the later one: all since the earlier, less those after the later
    later = torch.where(high_first, lowest, highest)
    sums = torch.where(high_first, from_high - from_low, from_low - from_high)
    sums = torch.cat([sums[..., :3] + later, sums[..., 3:4] + (later**2).sum(-1, keepdim=True), sums[..., 4:] + 1], -1)
    count = sums[..., 4:].clamp(min=1.0)
    mean = sums[..., :3] / count
    # across the axis the half cycle's mean is off by the quadrature motion (2 / pi of it on an
    # ellipse); there the midpoint of the two extremes is the centre
    midpoint = (highest + lowest) / 2
    centre = midpoint + ((mean - midpoint) * state.axis).sum(-1, keepdim=True) * state.axis
    mean_square = sums[..., 3:4] / count - 2 * (mean * centre).sum(-1, keepdim=True) + (centre**2).sum(-1, keepdim=True)
    return short * turned, centre, torch.sqrt(2 * mean_square.clamp(min=0.0))


HARMONIC_BUFFER_S = 0.3  # after a calibration buffer this long or longer, no harmonic centre
HARMONIC_MIN_SAMPLES = 10  # samples since the start before the fit is used
HARMONIC_BAND_HZ = (0.3, 3.0)  # a fitted frequency outside it is no fit (a dwell fits a slow oscillation)
HARMONIC_RESIDUAL = 1e-3  # a fit leaving more of the integrated stroke's sum of squares unexplained is no fit
HARMONIC_AXIS_SHARE = 0.9  # the fitted amplitude needs fits of coordinates making this much of the running axis


def _harmonic_over(state: FeatureState) -> torch.Tensor:
    """``[...]``: the harmonic fit can no longer act (a gap ended it, or the second turning point
    or the first whole cycle has come)."""
    return (state.harmonic[..., 1] > 0) | (state.turns[..., 1] * state.turns[..., 2] > 0) | (state.cycle[..., 3] > 0)


def _harmonic_sums(state: FeatureState, position: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
    """The harmonic fits' sums after ``position [..., 3]`` (``seen [...]``: measured).

    A harmonic oscillation about ``c`` obeys x'' = -w^2 (x - c); integrated twice from the
    stream's first sample, with w = x - x_0, it is linear in its unknowns:
    ``w(t) = v_0 t - w^2 W(t) + w^2 (c - x_0) t^2 / 2``, ``W`` the second integral of ``w``.
    The sums are its least-squares normal equations, one set per coordinate; integrating
    instead of differentiating keeps the marker noise out of them. Time is counted in samples,
    so that every constant is exact in any precision (an export may hold Python floats in
    float32). They stop growing at a gap (which ends the fit) and once the fit is no longer used.
    """
    h, position = state.harmonic, position.to(state.harmonic.dtype)
    count, ended, start_evidence = h[..., 0], h[..., 1], h[..., 2]
    per = h[..., 3:].unflatten(-1, (3, 14))  # per coordinate: x_0, last w, its 1st and 2nd integrals, 10 sums
    done = _harmonic_over(state)
    live = seen & ~done
    started = count > 0
    first_x = torch.where(started.unsqueeze(-1), per[..., 0], position)
    w = position - first_x
    # (at the first sample w, its last value and both integrals are 0, as the sums start)
    integral = per[..., 2] + (per[..., 1] + w) / 2
    integral2 = per[..., 3] + (per[..., 2] + integral) / 2
    t = count.unsqueeze(-1).expand_as(w)
    q = t * t / 2
    products = torch.stack([t * t, t * integral2, t * q, integral2 * integral2, integral2 * q, q * q,
                            t * w, integral2 * w, q * w, w * w], -1)
    per = torch.cat([torch.stack([first_x, w, integral, integral2], -1), per[..., 4:] + products], -1)
    start_evidence = torch.where(started, start_evidence, state.evidence.to(h.dtype))
    updated = torch.cat([torch.stack([count + 1, ended, start_evidence], -1), per.flatten(-2)], -1)
    gap = ~seen & started & ~done  # the integrals cannot be carried across it
    h = torch.cat([h[..., :1], torch.where(gap, 1.0, ended).unsqueeze(-1), h[..., 2:]], -1)
    return torch.where(live.unsqueeze(-1), updated, h)


def harmonic_fit(state: FeatureState, running: torch.Tensor, rate: float,
                 config: FeatureConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(weight ``[..., 1]``, centre ``[..., 3]``, squared angular frequency along the running
    axis ``[..., 1]``) of the harmonic fits; ``running [..., 3]`` is the centre the running
    statistics are taken around (:func:`running_centre`).

    Before the first turning point the running mean is the mean of part of a stroke, and until
    the second one (where :func:`half_cycle` takes over) of a stroke and a bit: off by up to an
    amplitude. The centre of the oscillation fitted to each coordinate is known a tenth of a
    second after the start on a near-harmonic stroke. A coordinate that is not one (its fit
    leaves more than ``HARMONIC_RESIDUAL`` of the sum of squares unexplained, or its fitted
    frequency is outside ``HARMONIC_BAND_HZ``) keeps the running centre, and the fitted centre
    counts along the running axis only, so a coordinate that barely moves cannot move it. The
    frequency is the fitted coordinates' (weighted by their share of the axis), 0 where they
    make less than ``HARMONIC_AXIS_SHARE`` of it. Weight 1 after a buffer of up to
    ``MIN_EVIDENCE`` samples (0 from ``HARMONIC_BUFFER_S``), from ``HARMONIC_MIN_SAMPLES``
    samples after the start until the second turning point, the first whole cycle, a gap or
    the end of the hand-over.
    """
    h, dtype = state.harmonic, running.dtype  # (the fit in float64, as its sums)
    per = h[..., 3:].unflatten(-1, (3, 14))
    # the symmetric normal matrix [[g0, g1, g2], [g1, g3, g4], [g2, g4, g5]] of t, W, t^2 / 2, solved
    # with its adjugate (no linalg: it exports): the coefficients are (v_0, -w^2, w^2 (c - x_0))
    g0, g1, g2, g3, g4, g5, b0, b1, b2, squares = per[..., 4:].unbind(-1)
    a00, a01, a02 = g3 * g5 - g4 * g4, g2 * g4 - g1 * g5, g1 * g4 - g2 * g3
    a11, a12, a22 = g0 * g5 - g2 * g2, g1 * g2 - g0 * g4, g0 * g3 - g1 * g1
    det = g0 * a00 + g1 * a01 + g2 * a02
    det_t, det_w, det_q = a00 * b0 + a01 * b1 + a02 * b2, a01 * b0 + a11 * b1 + a12 * b2, a02 * b0 + a12 * b1 + a22 * b2
    safe_det = torch.where(det == 0, torch.ones_like(det), det)
    omega2 = -det_w / safe_det * (rate * rate)  # (rad / sample)^2 -> (rad / s)^2
    unexplained = squares - (det_t * b0 + det_w * b1 + det_q * b2) / safe_det
    low, high = (2 * math.pi * f for f in HARMONIC_BAND_HZ)
    fitted = (omega2 > low**2) & (omega2 < high**2) & (det != 0) & (unexplained < HARMONIC_RESIDUAL * squares)
    fitted_centre = per[..., 0] - det_q / torch.where(fitted, det_w, torch.ones_like(det_w))
    fitted_centre = torch.where(fitted, fitted_centre.to(dtype), running)
    centre = running + ((fitted_centre - running) * state.axis).sum(-1, keepdim=True) * state.axis
    short = _short_buffer_weight(h[..., 2:3].to(dtype), HARMONIC_BUFFER_S * rate)
    on = (h[..., 0] > HARMONIC_MIN_SAMPLES) & ~_harmonic_over(state) & (state.evidence < config.handover_s * rate)
    share = state.axis**2 * fitted.to(dtype)
    along = share.sum(-1, keepdim=True)
    omega2_axis = (share * omega2.to(dtype)).sum(-1, keepdim=True) / along.clamp(min=1e-12)
    omega2_axis = torch.where(along >= HARMONIC_AXIS_SHARE, omega2_axis, 0.0)
    return short * on.unsqueeze(-1).to(short.dtype), centre, omega2_axis


CYCLE_LEVEL = 0.3  # half cycles are timed between crossings of +-0.3 amplitudes around the centre
CYCLE_GAP_S = 0.25  # a longer gap discards the half cycles being timed
HALF_CYCLE_BUFFER_S = 1.0  # after a calibration buffer this long or longer, no half-cycle centre


def whole_cycle_evidence(config: FeatureConfig, rate: float) -> float:
    """The evidence up to which the whole cycles are timed: the hand-over's end (``handover_s``),
    or, with ``drift_gate``, the whole stream after a buffer; never after a whole-trajectory
    calibration (``UNCALIBRATED_EVIDENCE``) nor without ``handover_s`` (0)."""
    if config.handover_s is None:
        return 0.0
    return UNCALIBRATED_EVIDENCE if config.drift_gate else min(config.handover_s * rate, UNCALIBRATED_EVIDENCE)


def _in_handover(state: FeatureState, rate: float, config: FeatureConfig) -> bool:
    """Whether any entry may still need the whole-cycle centre. Once every entry's evidence is
    past the hand-over its weight is 0 for good, and the eager step skips its ~35 operations;
    a traced or compiled step keeps them (no data-dependent branch)."""
    if config.handover_s is None:
        return False
    if torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export():
        return True
    return bool((state.evidence < whole_cycle_evidence(config, rate)).any())


def _fitting(state: FeatureState, rate: float, config: FeatureConfig) -> bool:
    """Whether any entry may still use the harmonic fit. Once none can (each has passed its
    second turning point, its first whole cycle or a gap, or had a buffer of
    ``HARMONIC_BUFFER_S`` or more) the eager step skips its sums and solve, whose weight would
    be 0; a traced or compiled step keeps them (no data-dependent branch)."""
    if not (config.harmonic_centre and _in_handover(state, rate, config)):
        return False
    if torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export():
        return True
    h = state.harmonic
    start = torch.where(h[..., 0] > 0, h[..., 2], state.evidence.to(h.dtype))
    return bool((~_harmonic_over(state) & (start < HARMONIC_BUFFER_S * rate)).any())


def _whole_cycle(state: FeatureState, position: torch.Tensor, seen: torch.Tensor, rate: float,
                 config: FeatureConfig) -> dict:
    """The whole-cycle statistics after ``position [..., 3]`` (finite; ``seen [...]``: measured).

    Half cycles are timed by the position on the running axis: with ``cycle_timing:
    crossings``, relative to the current centre, crossing from below -``CYCLE_LEVEL``
    amplitudes to above +``CYCLE_LEVEL`` or back; with ``turns`` (:func:`_turned`), at each
    turn, once back ``TURN_LEVEL`` amplitudes from the extreme. The hysteresis keeps noise from
    timing false half cycles, and positions, unlike the velocity, are precise enough there. The last two half cycles make a whole one, so its
    mean is known from 1 to 1.5 cycles after the start and renewed every half cycle. The
    samples of a gap of up to ``CYCLE_GAP_S`` are counted as the straight line across it; a
    longer gap discards the half cycles being timed.
    """
    one = torch.ones_like(position[..., :1])
    seen_w = seen.unsqueeze(-1).to(position.dtype)
    here = torch.cat([position, one], -1) * seen_w  # [..., 4]: the sample and its count
    missing = (state.gap.unsqueeze(-1) - 1).clamp(min=0).to(position.dtype) * seen_w  # lost just before it
    kept = missing <= CYCLE_GAP_S * rate
    bridge = missing * (torch.cat([state.last_position, one], -1) + here) / 2
    half = torch.where(kept, state.half + (state.half[..., 3:] > 0) * bridge, 0.0)
    last_half = torch.where(kept, state.last_half, 0.0)

    level = CYCLE_LEVEL * torch.sqrt(2 * state.mean_square)
    extra = {}
    if config.cycle_timing == "turns":
        side, extra["since_turn"] = _turned(state, position, seen)
    else:
        # (timed around the centre without the half cycle's, which then cannot keep itself from being replaced)
        along = ((position - running_centre(state, rate, config, with_half_cycle=False)) * state.axis).sum(-1)
        side = torch.where(seen & (along > level), 1.0, torch.where(seen & (along < -level), -1.0, state.side))
    crossing = ((side != state.side) & (state.side != 0)).unsqueeze(-1)
    whole = last_half + half
    complete = crossing & (half[..., 3:] > 0) & (last_half[..., 3:] > 0)
    if config.half_cycle_centre:
        extra.update(_turning_points(state, position, seen, level))
    cycle = torch.where(complete, torch.cat([whole[..., :3] / whole[..., 3:].clamp(min=1), one], -1), state.cycle)
    if config.drift_gate:
        extra["drift_gate"] = torch.where(complete[..., 0], drift_gate(state, cycle[..., :3], half[..., 3], last_half[..., 3]),
                                          state.drift_gate)
    return dict(
        **extra,
        side=side,
        cycle=cycle,
        last_half=torch.where(crossing, half, last_half),
        half=torch.where(crossing, here, half + (half[..., 3:] > 0) * here),
    )


TURN_LEVEL = 1.0  # amplitudes: a turn is timed once the position is back this far from its extreme since the last


def _turned(state: FeatureState, position: torch.Tensor, seen: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(side ``[...]``, since_turn ``[..., 2]``) after ``position`` for ``cycle_timing: turns``:
    the half cycles are timed at the turns, once the position on the running axis is back
    ``TURN_LEVEL`` amplitudes from its highest (then falling, -1) or lowest (rising, +1) since
    the last turn. Unlike the crossings of a level around the centre, the turns need no
    centre: a centre that lags a drift by more than the level cannot stop the timing."""
    along = (position * state.axis).sum(-1)
    level = TURN_LEVEL * torch.sqrt(2 * state.mean_square)
    first = state.gap == 0  # the first sample seen since the start
    high = torch.where(first, along, torch.maximum(state.since_turn[..., 0], along))
    low = torch.where(first, along, torch.minimum(state.since_turn[..., 1], along))
    fall = seen & (state.side >= 0) & (along < high - level)
    rise = seen & (state.side <= 0) & (along > low + level) & ~fall
    turned = fall | rise
    side = torch.where(fall, -1.0, torch.where(rise, 1.0, state.side))
    since = torch.stack([torch.where(turned, along, high), torch.where(turned, along, low)], -1)
    return side, torch.where(seen.unsqueeze(-1), since, state.since_turn)


DRIFT_GATE_LAG = (0.1, 0.2)  # amplitudes: the running mean's lag behind a whole cycle's mean that opens the gate, fully
DRIFT_GATE_BALANCE = 3.0  # a whole cycle whose one half lasts longer than this times the other holds a stop: gate shut


def drift_gate(state: FeatureState, mean: torch.Tensor, half: torch.Tensor, last_half: torch.Tensor) -> torch.Tensor:
    """The drift gate ``[...]`` at a whole cycle of mean ``mean [..., 3]`` and halves of ``half``
    and ``last_half`` samples ``[...]``: how far the running mean (``centre2``) lags that mean
    along the running axis, from 0 at ``DRIFT_GATE_LAG[0]`` amplitudes to 1 at
    ``DRIFT_GATE_LAG[1]``. A drifting centre opens it, so that the features are taken around
    the whole cycle's mean, which lags a drift by about a cycle where the running mean (3 s,
    twice) lags it by seconds; where the two agree the smooth running mean serves. A cycle
    whose halves differ in length by more than ``DRIFT_GATE_BALANCE`` times holds a stop (its
    mean is pulled to where the hand stood) and shuts the gate.
    """
    amplitude = torch.sqrt(2 * state.mean_square)
    lag = ((mean - state.centre2) * state.axis).sum(-1).abs() / amplitude
    low, high = DRIFT_GATE_LAG
    balanced = torch.maximum(half, last_half) <= DRIFT_GATE_BALANCE * torch.minimum(half, last_half)
    return ((lag - low) / (high - low)).clamp(0.0, 1.0) * balanced


def _turning_points(state: FeatureState, position: torch.Tensor, seen: torch.Tensor, level: torch.Tensor) -> dict:
    """The highest and lowest positions on the running axis since the stream's start, the sums
    of the samples since each, and whether it has turned back from each by ``level``
    (CYCLE_LEVEL amplitudes). An extreme within a third of ``level`` of the first sample is
    where the stream began, not a turn."""
    axis = torch.where(state.axis[..., :1] < 0, -state.axis, state.axis)  # a sign the running axis cannot flip
    u = (position * axis).sum(-1, keepdim=True)
    seen_, level = seen.unsqueeze(-1), level.unsqueeze(-1)
    first = seen_ & (state.turns[..., :1] == 0)
    here = torch.cat([position, u], -1)
    start = torch.where(first, torch.cat([u, state.evidence.unsqueeze(-1)], -1), state.extremes[..., 8:])
    high, low = state.extremes[..., :4], state.extremes[..., 4:8]
    new_high, new_low = first | (seen_ & (u > high[..., 3:])), first | (seen_ & (u < low[..., 3:]))
    high, low = torch.where(new_high, here, high), torch.where(new_low, here, low)
    sample = torch.cat([position, (position**2).sum(-1, keepdim=True), torch.ones_like(u)], -1) * seen_
    from_high = torch.where(new_high, sample, state.since[..., :5] + sample)
    from_low = torch.where(new_low, sample, state.since[..., 5:] + sample)
    turned_high = (state.turns[..., 1:2] > 0) | (seen_ & (high[..., 3:] - u > level) & (high[..., 3:] - start[..., :1] > level / 3))
    turned_low = (state.turns[..., 2:3] > 0) | (seen_ & (u - low[..., 3:] > level) & (start[..., :1] - low[..., 3:] > level / 3))
    seen_any = (state.turns[..., :1] > 0) | seen_
    return dict(extremes=torch.cat([high, low, start], -1),
                turns=torch.cat([seen_any, turned_high, turned_low], -1).to(position.dtype),
                since=torch.cat([from_high, from_low], -1))


def feature_step(
    state: FeatureState, position: torch.Tensor, rate: float, config: FeatureConfig
) -> tuple[torch.Tensor, torch.Tensor, FeatureState]:
    """Advance by one calibrated sample ``position [..., 3]`` (NaN = occluded).

    Returns ``features [..., 6]`` (position, velocity), ``valid [...]`` (a finite sample
    with a valid predecessor, so a velocity exists) and the new state.
    """
    seen = torch.isfinite(position).all(-1)
    velocity, valid, new_state = _advanced(state, position, seen, rate)
    if config.scale == "none":
        features = torch.cat([position, velocity], -1)
    else:
        features = _adaptive_features(state, new_state, position, velocity, seen, valid, rate, config)
    features = features.masked_fill(~valid.unsqueeze(-1), float("nan"))
    return features, valid, new_state


def _advanced(state: FeatureState, position: torch.Tensor, seen: torch.Tensor,
              rate: float) -> tuple[torch.Tensor, torch.Tensor, FeatureState]:
    """The velocity ``[..., 3]`` from the last valid sample (over the samples since), whether it
    exists (``valid [...]``), and the new state: last position and gap advanced, the running
    statistics those of ``state`` (the adaptive scaling then replaces them)."""
    has_previous = state.gap > 0
    steps = state.gap.clamp(min=1).to(position.dtype).unsqueeze(-1)
    velocity = (position - state.last_position) * (rate / steps)
    valid = seen & has_previous
    new_state = FeatureState(
        last_position=torch.where(seen.unsqueeze(-1), position, state.last_position),
        gap=torch.where(has_previous, state.gap + 1, state.gap).masked_fill(seen, 1),
        frame=state.frame,
        centre=state.centre,
        centre2=state.centre2,
        covariance=state.covariance,
        axis=state.axis,
        mean_square=state.mean_square,
        velocity_square=state.velocity_square,
        evidence=state.evidence,
        half=state.half,
        last_half=state.last_half,
        cycle=state.cycle,
        side=state.side,
        since_turn=state.since_turn,
        drift_gate=state.drift_gate,
        extremes=state.extremes,
        turns=state.turns,
        since=state.since,
        harmonic=state.harmonic,
    )
    return velocity, valid, new_state


def _adaptive_features(state: FeatureState, new_state: FeatureState, position: torch.Tensor, velocity: torch.Tensor,
                       seen: torch.Tensor, valid: torch.Tensor, rate: float, config: FeatureConfig) -> torch.Tensor:
    """The ``"adaptive"`` features ``[..., 6]`` of ``position`` and ``velocity`` (see the module
    docstring), the running statistics of ``state`` updated into ``new_state`` in place."""
    evidence, alpha, alpha2 = _averaging_weights(state.evidence, seen, position.dtype, rate, config)
    seen_w = (alpha * seen.to(position.dtype)).unsqueeze(-1)
    valid_w = alpha * valid.to(position.dtype)
    safe = torch.where(seen.unsqueeze(-1), position, state.centre)
    safe_velocity = velocity.masked_fill(torch.isnan(velocity), 0.0)
    centre = state.centre + seen_w * (safe - state.centre)
    centre2 = state.centre2 + (alpha2 * seen.to(position.dtype)).unsqueeze(-1) * (centre - state.centre2)
    new_state.centre, new_state.centre2, new_state.evidence = centre, centre2, evidence
    if _in_handover(state, rate, config):  # the whole-cycle centre only serves the hand-over
        for name, value in _whole_cycle(state, safe, seen, rate, config).items():
            setattr(new_state, name, value)
    running = running_centre(new_state, rate, config)
    offset = safe - running
    # the features' position only: the running statistics keep their centre
    feature_offset, fit = offset, None
    if _fitting(state, rate, config):
        new_state.harmonic = _harmonic_sums(state, safe, seen)
        fit = harmonic_fit(new_state, running, rate, config)
        weight_fit, centre_fit, _ = fit
        feature_offset = offset - weight_fit * (centre_fit - running)
    mean_square = state.mean_square + seen_w[..., 0] * ((offset**2).sum(-1) - state.mean_square)
    velocity_square = state.velocity_square + valid_w * ((safe_velocity**2).sum(-1) - state.velocity_square)
    new_state.mean_square, new_state.velocity_square = mean_square, velocity_square
    if config.running_axis:
        feature_offset, velocity = _in_running_frame(state, new_state, offset, seen_w, feature_offset, velocity)
    amplitude = _position_amplitude(new_state, mean_square, feature_offset, velocity, fit, rate, config)
    velocity_amplitude = torch.sqrt(2 * velocity_square).unsqueeze(-1)
    return torch.cat([feature_offset / amplitude, velocity / velocity_amplitude], -1)


def _averaging_weights(evidence: torch.Tensor, seen: torch.Tensor, dtype: torch.dtype, rate: float,
                       config: FeatureConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(evidence after this sample, the running statistics' weight of it, the centre's second
    stage's): ``max(alpha, 1 / evidence)`` and ``min(max(alpha, 2 / evidence), 1)``, ``alpha``
    the exponential average's of time constant ``time_constant_s``; ``[...]`` each."""
    evidence = evidence + seen.to(dtype)
    exponential = 1.0 - math.exp(-1.0 / (config.time_constant_s * rate))
    alpha = evidence.reciprocal().clamp(min=exponential)
    # the second stage averages the first with linearly growing weights (2 / evidence) while
    # evidence is short, so the early, poor first-stage centres fade quickly
    alpha2 = (2 * evidence.reciprocal()).clamp(min=exponential, max=1.0)
    return evidence, alpha, alpha2


def _in_running_frame(state: FeatureState, new_state: FeatureState, offset: torch.Tensor, seen_w: torch.Tensor,
                      feature_offset: torch.Tensor, velocity: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``feature_offset`` and ``velocity`` ``[..., 3]`` rotated into the running frame (the
    running principal axis on +x), after updating the running covariance with ``offset`` (its
    weight ``seen_w [..., 1]``) and the axis by one power-iteration step, into ``new_state``."""
    outer = offset.unsqueeze(-1) * offset.unsqueeze(-2)
    covariance = state.covariance + seen_w.unsqueeze(-1) * (outer - state.covariance)
    axis = (covariance @ state.axis.unsqueeze(-1)).squeeze(-1)
    axis = axis / axis.norm(dim=-1, keepdim=True)  # C is positive semi-definite: never flips the sign
    new_state.covariance, new_state.axis = covariance, axis
    to_running = rotation_onto_x(axis)
    return (to_running @ feature_offset.unsqueeze(-1)).squeeze(-1), (to_running @ velocity.unsqueeze(-1)).squeeze(-1)


def _position_amplitude(new_state: FeatureState, mean_square: torch.Tensor, feature_offset: torch.Tensor,
                        velocity: torch.Tensor, fit: tuple | None, rate: float, config: FeatureConfig) -> torch.Tensor:
    """The amplitude ``[..., 1]`` the position is divided by: the running RMS one, giving way to
    the half cycle's (``half_cycle_centre``) and to the fitted oscillation's (``fit``, the
    :func:`harmonic_fit` if it is computed), from the position and velocity along the axis."""
    amplitude = torch.sqrt(2 * mean_square).unsqueeze(-1)
    if config.half_cycle_centre:
        weight_half, _, amplitude_half = half_cycle(new_state, rate)
        amplitude = amplitude + weight_half * (amplitude_half - amplitude)
    if fit is not None:
        weight_fit, _, omega2_fit = fit
        along, speed = feature_offset[..., :1], velocity[..., :1]
        amplitude_fit = torch.sqrt(along * along + speed * speed / omega2_fit.clamp(min=1e-6))
        amplitude = torch.where((weight_fit > 0) & (omega2_fit > 0),
                                amplitude + weight_fit * (amplitude_fit - amplitude), amplitude)
    return amplitude


def features_offline(
    positions: torch.Tensor, rate: float, config: FeatureConfig, frame: torch.Tensor | None = None,
    calibration_samples=None, start: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Features ``[..., T, 6]`` and validity ``[..., T]`` of calibrated ``positions [..., T, 3]``.

    ``frame [..., 3, 3]`` is the rotation of their calibration (identity if None), fitted on
    ``calibration_samples`` (int or ``[...]``; None: the whole trajectory); ``start [..., 2]``
    the running statistics' start from its buffer (:func:`running_start`; None: the priors).
    """
    state = FeatureState.initial(positions.shape[:-2], config, positions.dtype, positions.device)
    if frame is not None:
        state.calibrated_by(frame, calibration_samples, start)
    features, valid = [], []
    for t in range(positions.shape[-2]):
        f, v, state = feature_step(state, positions[..., t, :], rate, config)
        features.append(f)
        valid.append(v)
    return torch.stack(features, -2), torch.stack(valid, -1)


@dataclass
class Normaliser:
    """Min-max scaling of each feature to [-1, 1], fitted on train+val features only."""

    low: torch.Tensor
    high: torch.Tensor

    @classmethod
    def fit(cls, features: torch.Tensor) -> "Normaliser":
        flat = features.reshape(-1, features.shape[-1])
        flat = flat[torch.isfinite(flat).all(-1)]
        low, high = flat.min(0).values, flat.max(0).values
        return cls(low=low, high=torch.maximum(high, low + 1e-6))

    @classmethod
    def identity(cls, dim: int = FEATURE_DIM) -> "Normaliser":
        return cls(low=-torch.ones(dim), high=torch.ones(dim))

    def __call__(self, features: torch.Tensor) -> torch.Tensor:
        low, high = self.low.to(features), self.high.to(features)
        return 2 * (features - low) / (high - low) - 1

    def state_dict(self) -> dict:
        return {"low": self.low.clone(), "high": self.high.clone()}

    @classmethod
    def from_state_dict(cls, state: dict) -> "Normaliser":
        return cls(low=state["low"], high=state["high"])
