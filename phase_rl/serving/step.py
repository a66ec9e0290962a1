"""The one streaming step of the estimator, and the offline paths built on it.

:func:`estimator_step` advances a batch of trajectories by one calibrated sample:
feature step -> normalisation -> window (or carried LSTM state) -> network -> phase.
The offline evaluation (:func:`stream_phases`), :class:`phase_rl.serving.OnlinePhaseEstimator`
and the env's ``PhaseEstimator`` transform all call it, so they cannot disagree.

During a gap (NaN samples) and until ``w`` valid samples have come back, the output is
extrapolated at the recently estimated frequency and flagged ``measured = False``;
before the first estimate (warm-up) it is NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

from phase_rl.modules.lstm import TrainedEstimator, sincos_to_phase
from phase_rl.signal.calibration import Calibration
from phase_rl.signal.circular import wrap
from phase_rl.signal.features import (
    FEATURE_DIM,
    FeatureConfig,
    FeatureState,
    buffer_statistics,
    feature_step,
    features_offline,
    running_start,
)

FREQUENCY_TIME_CONSTANT_S = 0.5  # smoothing of the phase increment used to extrapolate gaps
DTYPE = torch.float32  # the network, its state and the phases
#: the feature step's arithmetic and state: float32 rounding of a near-still marker's positions,
#: divided by its small running amplitude, would move the phase by ~1e-4 rad
FEATURE_DTYPE = torch.float64


@dataclass
class StreamState:
    """Everything an estimator remembers about each of ``N`` trajectories."""

    features: FeatureState
    window: torch.Tensor  # [N, w, 6] last normalised feature vectors
    run: torch.Tensor  # [N] consecutive valid samples so far
    hidden: torch.Tensor  # [layers, N, H] streaming LSTM state
    cell: torch.Tensor  # [layers, N, H]
    phase: torch.Tensor  # [N] last output (NaN before the first)
    increment: torch.Tensor  # [N] smoothed phase increment per sample (NaN until known)
    measured: torch.Tensor  # [N] was the last output measured (not extrapolated)

    @classmethod
    def initial(cls, estimator: TrainedEstimator, n: int, device=None, calibration_samples=None) -> "StreamState":
        """Before the first sample; ``calibration_samples`` as :meth:`FeatureState.initial` takes it."""
        cfg = estimator.config
        device = torch.device(device) if device is not None else next(estimator.parameters()).device
        lstm_shape = (cfg.num_layers, n, cfg.hidden_size)
        return cls(
            features=FeatureState.initial((n,), cfg.features, FEATURE_DTYPE, device, calibration_samples),
            window=torch.zeros(n, cfg.window, FEATURE_DIM, dtype=DTYPE, device=device),
            run=torch.zeros(n, dtype=torch.long, device=device),
            hidden=torch.zeros(lstm_shape, dtype=DTYPE, device=device),
            cell=torch.zeros(lstm_shape, dtype=DTYPE, device=device),
            phase=torch.full((n,), float("nan"), dtype=DTYPE, device=device),
            increment=torch.full((n,), float("nan"), dtype=DTYPE, device=device),
            measured=torch.zeros(n, dtype=torch.bool, device=device),
        )

    def reset_where(self, mask: torch.Tensor, estimator: TrainedEstimator, calibration_samples=None) -> None:
        """Reset, in place, the trajectories where ``mask [N]`` is True."""
        self.update_where(mask, StreamState.initial(estimator, mask.numel(), mask.device, calibration_samples))

    def update_where(self, mask: torch.Tensor, other: "StreamState") -> None:
        """Take, in place, ``other``'s state for the trajectories where ``mask [N]`` is True."""
        for f in fields(self):
            if f.name == "features":
                continue
            old, new = getattr(self, f.name), getattr(other, f.name)
            if f.name in ("hidden", "cell"):
                setattr(self, f.name, torch.where(mask.view(1, -1, 1), new, old))
            else:
                setattr(self, f.name, torch.where(mask.view((-1,) + (1,) * (old.dim() - 1)), new, old))
        self.features.update_where(mask, other.features)


def lstm_cell_step(network, features: torch.Tensor, valid: torch.Tensor, restart: torch.Tensor,
                   hidden: torch.Tensor, cell: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One sample of the streaming LSTM for ``N`` trajectories: normalised features ``[N, 6]``,
    the state restarted from zeros where ``restart [N]`` (a run of valid samples begins) and held
    where not ``valid [N]``. Returns (sin, cos) ``[N, 2]`` and the new ``hidden``, ``cell``."""
    fresh = restart.view(1, -1, 1)
    sincos, (h1, c1) = network.step(features, (hidden.masked_fill(fresh, 0.0), cell.masked_fill(fresh, 0.0)))
    keep = valid.view(1, -1, 1)
    return sincos, torch.where(keep, h1, hidden), torch.where(keep, c1, cell)


@torch.no_grad()
def estimator_step(
    estimator: TrainedEstimator, state: StreamState, calibrated: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, StreamState]:
    """Advance by one calibrated sample ``[N, 3]`` (metres, NaN = occluded).

    Returns the phase ``[N]`` (NaN during warm-up), whether it was measured by the network
    (False while extrapolating through a gap) ``[N]``, and the new state.
    """
    cfg = estimator.config
    features, valid, feature_state = feature_step(state.features, calibrated.to(FEATURE_DTYPE), estimator.rate, cfg.features)
    features = estimator.normalise(features.to(DTYPE))
    run = (state.run + 1).masked_fill(~valid, 0)
    ready = valid & (run >= cfg.window)
    hidden, cell = state.hidden, state.cell
    if cfg.streaming:
        sincos, hidden, cell = lstm_cell_step(estimator.network, features, valid, run == 1, hidden, cell)
        window = state.window
    else:
        shifted = torch.cat([state.window[:, 1:], features.unsqueeze(1)], 1)
        window = torch.where(valid.view(-1, 1, 1), shifted, state.window)
        sincos = estimator.network.window_output(window)
    network_phase = sincos_to_phase(sincos)

    alpha = 1.0 - math.exp(-1.0 / (FREQUENCY_TIME_CONSTANT_S * estimator.rate))
    step = wrap(network_phase - state.phase)
    both = ready & state.measured
    smoothed = torch.where(torch.isnan(state.increment), step, state.increment + alpha * (step - state.increment))
    increment = torch.where(both, smoothed, state.increment)
    extrapolated = wrap(state.phase + state.increment.masked_fill(torch.isnan(state.increment), 0.0))
    phase = torch.where(ready, network_phase, extrapolated)

    new_state = StreamState(feature_state, window, run, hidden, cell, phase, increment, ready)
    return phase, ready, new_state


class EagerStep:
    """:func:`estimator_step` run by PyTorch as it is (the ``torch`` backend, any device).

    Every backend of :func:`step_function` has these methods. Its state is its own (a
    :class:`StreamState` here, one packed tensor for ``compile``), so a caller only makes it
    with :meth:`initial`, changes it through these methods and passes it back; :meth:`view`
    shows it as a :class:`StreamState`. Each method returns the new state.
    """

    def __init__(self, estimator: TrainedEstimator):
        self.estimator = estimator

    def __call__(self, state, calibrated: torch.Tensor):
        """``(phase [N], measured [N], new state)`` after one calibrated sample ``[N, 3]``."""
        return estimator_step(self.estimator, state, calibrated)

    def initial(self, n: int, device=None, calibration_samples=None):
        """The state of ``n`` trajectories before their first sample (:meth:`StreamState.initial`)."""
        return StreamState.initial(self.estimator, n, device, calibration_samples)

    def view(self, state) -> StreamState:
        return state

    def with_frame(self, state, frame: torch.Tensor, start: torch.Tensor | None = None, where: torch.Tensor | None = None):
        """The state with the calibration's rotation ``frame [N, 3, 3]`` (lab -> calibrated), and
        where ``where [N]`` (a buffer just filled) the running statistics from ``start [N, 2]``
        (:meth:`FeatureState.start_running`; None: as they are)."""
        state.features.frame = frame.to(state.features.frame)
        if start is not None:
            state.features.start_running(start, where)
        return state

    def calibrated_by(self, state, rotation: torch.Tensor, samples, start: torch.Tensor | None = None):
        """The state starting from a calibration fitted on ``samples`` (:meth:`FeatureState.calibrated_by`)."""
        state.features.calibrated_by(rotation, samples, start)
        return state

    def reset_where(self, state, mask: torch.Tensor, calibration_samples=None):
        """The state with the trajectories where ``mask [N]`` is True reset."""
        state.reset_where(mask, self.estimator, calibration_samples)
        return state

    def update_where(self, state, mask: torch.Tensor, other):
        """``other`` where ``mask [N]`` is True, ``state`` elsewhere."""
        state.update_where(mask, other)
        return state


def trajectory_features(
    calibrated: torch.Tensor, rate: float, config: FeatureConfig, frame: torch.Tensor | None = None,
    calibration_samples=None, start: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw features ``[N, T, 6]`` (float32) and validity ``[N, T]`` of calibrated trajectories, offline.

    The same dtypes and feature step as :func:`estimator_step`; with ``TrainedEstimator.normalise``
    on top this is exactly what the network sees online. ``frame`` is the calibration's rotation,
    fitted on the first ``calibration_samples`` (int or ``[N]``; None: the whole trajectory);
    ``start [N, 2]`` the running statistics' start from that buffer (:func:`buffer_start`).
    """
    features, valid = features_offline(calibrated.to(FEATURE_DTYPE), rate, config, frame, calibration_samples, start)
    return features.to(DTYPE), valid


def calibrate(positions: torch.Tensor, samples: int | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Calibrated ``[N, T, 3]`` and the rotations ``[N, 3, 3]``: fitted on each whole
    trajectory (None) or on its first ``samples``."""
    positions = positions.to(torch.float64)
    calibration = Calibration.fit(positions, samples)
    return calibration.apply(positions), calibration.rotation


def buffer_start(calibrated: torch.Tensor, samples: int | None, rate: float, config: FeatureConfig) -> torch.Tensor | None:
    """The running statistics' start ``[N, 2]`` (:func:`phase_rl.signal.features.running_start`)
    from the buffer of the first ``samples`` of calibrated trajectories ``[N, T, 3]``; None
    after a whole-trajectory calibration (``samples`` None), or without ``buffer_statistics``."""
    if samples is None:
        return None
    return running_start(buffer_statistics(calibrated[:, :samples].to(FEATURE_DTYPE)), samples, rate, config)


def stream_phases(
    estimator: TrainedEstimator, calibrated: torch.Tensor, frame: torch.Tensor | None = None,
    calibration_samples: int | None = None, start: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Phases and ``measured`` flags ``[N, T]`` of calibrated trajectories ``[N, T, 3]``, sample by
    sample; ``frame``, ``calibration_samples`` and ``start`` as :func:`trajectory_features` takes them."""
    n, length, _ = calibrated.shape
    state = StreamState.initial(estimator, n, calibrated.device)
    if frame is not None:
        state.features.calibrated_by(frame, calibration_samples, start)
    phases = torch.empty(n, length, dtype=DTYPE, device=calibrated.device)
    measured = torch.empty(n, length, dtype=torch.bool, device=calibrated.device)
    for t in range(length):
        phases[:, t], measured[:, t], state = estimator_step(estimator, state, calibrated[:, t])
    return phases, measured


def estimate_offline(
    estimator: TrainedEstimator, positions: torch.Tensor, calibration_samples: int | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The online estimate of whole trajectories ``[N, T, 3]`` (metres, at the model's rate).

    With ``calibration_samples = l`` the estimator sees nothing before the buffer of the
    first l samples is full (its samples 0..l-2 are withheld, as :class:`OnlinePhaseEstimator`
    and the env's ``CalibrationBuffer`` withhold them); None calibrates on everything.
    """
    calibrated, frame = calibrate(positions, calibration_samples)
    start = buffer_start(calibrated, calibration_samples, estimator.rate, estimator.config.features)
    if calibration_samples:
        calibrated[:, : calibration_samples - 1] = float("nan")
    return stream_phases(estimator, calibrated, frame, calibration_samples, start)
