"""The fast path for whole recordings: :func:`estimate_recording`.

:func:`phase_rl.serving.step.estimate_offline` runs a recording through the streaming step
sample by sample, ~3 ms of tensor-op dispatch per sample. :func:`estimate_recording` computes
the same phases in three passes over the whole recording:

1. the causal features of each trajectory, in one plain-Python loop
   (:func:`phase_rl.signal.features_loop.features_of_trajectory`);
2. the network over all trajectories at once: the streaming LSTM's cell stepped over time
   with the step's own arithmetic (restarted from zeros at the first valid sample after a gap,
   held through it; a window network: all windows in one call);
3. the extrapolation through gaps (:func:`estimator_step`'s smoothed phase increment), a
   loop over float32 scalars, as the step computes it.

tests/test_estimate_fast.py proves that its phases are the streaming step's sample by sample
(to 1e-5 rad, near-still markers included; NaN at the same places).
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import numpy as np
import torch

from phase_rl.modules.lstm import TrainedEstimator, sincos_to_phase
from phase_rl.serving.step import (
    DTYPE,
    FEATURE_DTYPE,
    FREQUENCY_TIME_CONSTANT_S,
    buffer_start,
    calibrate,
    lstm_cell_step,
)
from phase_rl.signal.features import FeatureState
from phase_rl.signal.features_loop import features_of_trajectory


def estimate_recording(
    estimator: TrainedEstimator, positions: torch.Tensor, calibration_samples: int | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """What :func:`phase_rl.serving.step.estimate_offline` returns for ``positions [N, T, 3]``
    (metres, at the model's rate): phases and ``measured`` flags ``[N, T]``, computed per
    recording instead of per sample."""
    calibrated, frame = calibrate(positions.cpu(), calibration_samples)
    start = buffer_start(calibrated, calibration_samples, estimator.rate, estimator.config.features)
    if calibration_samples:
        calibrated[:, : calibration_samples - 1] = float("nan")
    features, valid = recording_features(estimator, calibrated.to(FEATURE_DTYPE), frame, calibration_samples, start)
    ready = valid & (_runs(valid) >= estimator.config.window)
    network_phase = _network_phases(estimator, features, valid, ready)
    phases = np.stack([_extrapolated(p, r, estimator.rate) for p, r in zip(network_phase.numpy(), ready.numpy())])
    return torch.from_numpy(phases).to(positions.device), ready.to(positions.device)


def recording_features(
    estimator: TrainedEstimator, calibrated: torch.Tensor, frame: torch.Tensor, calibration_samples: int | None,
    start: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw features ``[N, T, 6]`` (float32) and validity ``[N, T]`` of calibrated ``[N, T, 3]`` (float64),
    as :func:`phase_rl.serving.step.trajectory_features` gives them (``start [N, 2]`` as it takes it)."""
    config = estimator.config.features
    features, valid = [], []
    starts = [None] * len(calibrated) if start is None else start
    for trajectory, rotation, begin in zip(calibrated, frame, starts):
        state = FeatureState.initial((), config, FEATURE_DTYPE)
        state.calibrated_by(rotation, calibration_samples, begin)
        f, v = features_of_trajectory(trajectory.numpy(), state, estimator.rate, config)
        features.append(f)
        valid.append(v)
    return torch.from_numpy(np.stack(features)), torch.from_numpy(np.stack(valid))


def _runs(valid: torch.Tensor) -> torch.Tensor:
    """``[N, T]``: consecutive valid samples up to and including each (0 where not valid)."""
    count = valid.long().cumsum(-1)
    since_invalid = torch.where(valid, torch.zeros_like(count), count).cummax(-1).values
    return count - since_invalid


@contextmanager
def _one_thread():
    """Torch on one thread meanwhile: the recurrence is thousands of small matrix products, which
    a second thread only slows down (by 100x on a busy host: the threads wait on each other)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@torch.no_grad()
@_one_thread()
def _network_phases(estimator: TrainedEstimator, features: torch.Tensor, valid: torch.Tensor,
                    ready: torch.Tensor) -> torch.Tensor:
    """The network's phase ``[N, T]`` at every sample where it is used (``ready``; NaN elsewhere)."""
    device = next(estimator.parameters()).device
    inputs = estimator.normalise(features).to(device)
    network = estimator.network
    if estimator.config.streaming:
        return _streamed_phases(network, inputs, valid.to(device)).cpu().masked_fill(~ready, float("nan"))
    phases = torch.full(valid.shape, float("nan"), dtype=DTYPE)
    rows, ends = torch.nonzero(ready, as_tuple=True)
    if len(rows):
        offsets = torch.arange(1 - estimator.config.window, 1)
        windows = inputs[rows.to(device)[:, None], (ends[:, None] + offsets).to(device)]
        phases[rows, ends] = sincos_to_phase(network.window_output(windows)).cpu()
    return phases


def _streamed_phases(network, inputs: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The streaming network's phase ``[N, T]`` of normalised features ``[N, T, 6]``: the step's
    own :func:`lstm_cell_step` over time for all trajectories at once (a whole-sequence
    ``nn.LSTM`` kernel rounds otherwise, which a near-still marker's phase amplifies to 1e-4 rad)."""
    n, length, _ = inputs.shape
    hidden = torch.zeros(network.lstm.num_layers, n, network.lstm.hidden_size, dtype=inputs.dtype, device=inputs.device)
    cell = torch.zeros_like(hidden)
    sincos = torch.empty(n, length, 2, dtype=inputs.dtype, device=inputs.device)
    restart = torch.cat([valid[:, :1], valid[:, 1:] & ~valid[:, :-1]], 1)
    for t in range(length):
        sincos[:, t], hidden, cell = lstm_cell_step(network, inputs[:, t], valid[:, t], restart[:, t], hidden, cell)
    return sincos_to_phase(sincos)


def _wrap32(phase: np.float32) -> np.float32:
    """:func:`phase_rl.signal.circular.wrap` of one float32, as torch computes it in float32."""
    turn, half = np.float32(2 * math.pi), np.float32(math.pi)
    shifted = np.float32(phase + half)
    wrapped = np.float32(np.fmod(shifted, turn))
    if wrapped != 0 and wrapped < 0:
        wrapped = np.float32(wrapped + turn)
    wrapped = np.float32(wrapped - half)
    return half if wrapped == -half else wrapped


def _extrapolated(network_phase: np.ndarray, ready: np.ndarray, rate: float) -> np.ndarray:
    """The output phase ``[T]`` of one trajectory: the network's where ``ready``, elsewhere the
    last phase advanced at the smoothed increment (:func:`estimator_step`), in float32."""
    alpha = np.float32(1.0 - math.exp(-1.0 / (FREQUENCY_TIME_CONSTANT_S * rate)))
    out = np.full(len(ready), np.nan, dtype=np.float32)
    first = np.flatnonzero(ready)
    if not len(first):
        return out
    phase, increment, measured = np.float32(np.nan), np.float32(np.nan), False
    for t in range(int(first[0]), len(ready)):
        if ready[t]:
            network = network_phase[t]
            if measured:
                step = _wrap32(np.float32(network - phase))
                increment = step if np.isnan(increment) else np.float32(increment + np.float32(alpha * np.float32(step - increment)))
            phase = network
        else:
            phase = _wrap32(np.float32(phase + (np.float32(0) if np.isnan(increment) else increment)))
        measured = bool(ready[t])
        out[t] = phase
    return out
