"""``OnlinePhaseEstimator``: the phase of markers sample by sample, the API a lab program calls."""

from __future__ import annotations

import numpy as np
import torch

from phase_rl.data.trajectory import Trajectory
from phase_rl.errors import PhaseRLError
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.backends import resolve_backend, step_function
from phase_rl.serving.recording import estimate_recording
from phase_rl.serving.step import DTYPE, buffer_start
from phase_rl.signal.calibration import Calibration


def _resample(values: np.ndarray, rate_in: float, rate_out: float) -> np.ndarray:
    """Linear resampling of ``values [T, ...]`` (NaN kept where a neighbour is NaN)."""
    t_in = np.arange(len(values)) / rate_in
    t_out = np.arange(int(np.floor(t_in[-1] * rate_out)) + 1) / rate_out
    flat = values.reshape(len(values), -1)
    out = np.stack([np.interp(t_out, t_in, column) for column in flat.T], -1)
    return out.reshape((len(t_out),) + values.shape[1:])


class OnlinePhaseEstimator:
    """Phase of one or more oscillating markers, sample by sample, from past samples only.

    >>> estimator = OnlinePhaseEstimator.from_checkpoint()   # the shipped estimator
    >>> estimator.reset(2)
    >>> phases = estimator.step(positions)                    # positions [2, 3], metres, 100 Hz

    Calibration (centre + rotation of the movement axis onto +x) is fitted on a buffer of
    the first ``calibration_samples`` samples; the output is NaN until it is full and the
    network's window has filled after it (``warmup`` samples in all).
    """

    def __init__(self, estimator: TrainedEstimator, calibration_samples: int = 200, backend: str = "auto"):
        if calibration_samples < 2:
            raise PhaseRLError(f"calibration.samples must be >= 2, got {calibration_samples}")
        self.estimator = estimator
        self.calibration_samples = int(calibration_samples)
        self.backend = resolve_backend(backend)  # what runs: auto resolved to compile or torch
        self._step = step_function(estimator, self.backend)
        self._device = next(estimator.parameters()).device
        self._forget(1)

    @classmethod
    def from_checkpoint(
        cls, path=None, calibration_samples: int = 200, device="cpu", backend: str = "auto"
    ) -> "OnlinePhaseEstimator":
        """Load a checkpoint (None: the one shipped with phase_rl).

        ``backend`` (:func:`phase_rl.serving.backends.step_function`): ``auto`` runs the step
        compiled where a C++ compiler is present (compiled once per machine, about a minute, then
        loaded from the disk cache), else eagerly; ``torch``, ``compile`` or ``onnxruntime``
        (``phase_rl[export]``) choose. All give the same phases to float tolerance.
        """
        return cls(TrainedEstimator.load(path, device), calibration_samples, backend)

    @property
    def rate(self) -> float:
        """The sampling rate (Hz) the estimator was trained at; ``step`` expects it."""
        return self.estimator.rate

    @property
    def device(self) -> torch.device:
        """Where the estimator's network (and so its state) lives; ``step`` moves samples there."""
        return self._device

    @property
    def warmup(self) -> int:
        """Samples before the first phase: the calibration buffer, then a full window."""
        return self.calibration_samples + self.estimator.config.window

    def reset(self, n: int) -> None:
        """Forget everything; the next ``step`` takes ``n`` trajectories.

        Also runs one throwaway step of ``n`` occluded samples, so that a backend that
        compiles (``compile``) does it here and not on the first live sample."""
        self._forget(n)
        self._step(self._step.initial(self.n, self._device), torch.full((self.n, 3), float("nan"), dtype=DTYPE, device=self._device))

    def _forget(self, n: int) -> None:
        self.n = int(n)
        self._buffer: list[torch.Tensor] = []
        self._calibration: Calibration | None = None
        self._calibration_numpy: Calibration | None = None  # the same, of numpy arrays
        self._state = self._step.initial(self.n, self._device)
        self.measured = torch.zeros(self.n, dtype=torch.bool, device=self._device)

    def step(self, positions) -> np.ndarray | torch.Tensor:
        """Phases ``[n]`` for the next sample ``positions [n, 3]`` (metres; NaN = occluded)."""
        as_numpy = not isinstance(positions, torch.Tensor)
        # a numpy sample stays in numpy up to the step's input: a live caller's sample arrives on
        # a cold cache, where each tensor operation costs ~0.1 ms (docs/speed.md)
        sample = np.asarray(positions, dtype=np.float64) if as_numpy else positions.to(self._device, torch.float64)
        if sample.shape != (self.n, 3):
            raise PhaseRLError(f"step: positions must be [{self.n}, 3] (after reset({self.n})), got {list(sample.shape)}")
        if self._calibration is None:
            self._buffer.append(torch.as_tensor(sample, device=self._device))
            if len(self._buffer) < self.calibration_samples:
                phase = torch.full((self.n,), float("nan"), dtype=DTYPE, device=self._device)
                return phase.cpu().numpy() if as_numpy else phase
            buffer = torch.stack(self._buffer, 1)
            self._calibration = Calibration.fit(buffer)
            self._calibration_numpy = self._calibration.numpy()
            start = buffer_start(self._calibration.apply(buffer), self.calibration_samples, self.rate,
                                 self.estimator.config.features)
            self._state = self._step.calibrated_by(self._state, self._calibration.rotation, self.calibration_samples, start)
            self._buffer = []
        if as_numpy:
            calibrated = torch.from_numpy(self._calibration_numpy.apply(sample)).to(self._device)
        else:
            calibrated = self._calibration.apply(sample)
        phase, self.measured, self._state = self._step(self._state, calibrated)
        return phase.cpu().numpy() if as_numpy else phase

    def estimate(self, trajectory: Trajectory | np.ndarray, rate: float | None = None) -> np.ndarray:
        """Causal phases of a whole recording: ``[T]`` for a trajectory (a :class:`Trajectory`
        or positions ``[T, 3]``), ``[T, n]`` for ``n`` markers at once (positions ``[T, n, 3]``);
        at ``rate`` (None: the model's), resampled to the model's rate and back.

        The phases :meth:`step` gives sample by sample after ``reset(n)`` (to float rounding:
        1e-5 rad), computed for the whole recording at once (:func:`estimate_recording`), tens
        of times faster. Also sets ``self.measured`` (the shape of the phases): False during
        warm-up and while extrapolating a gap.
        """
        if isinstance(trajectory, Trajectory):
            positions, rate = trajectory.positions, trajectory.rate
        else:
            positions, rate = np.asarray(trajectory, dtype=np.float64), rate or self.rate
        if positions.ndim not in (2, 3) or positions.shape[-1] != 3:
            raise PhaseRLError(f"estimate: positions must be [T, 3] or [T, n, 3], got {list(positions.shape)}")
        if len(positions) < self.warmup:
            raise PhaseRLError(
                f"recording has {len(positions)} samples, shorter than the warm-up of {self.warmup} "
                f"({self.warmup / self.rate:.2f} s)"
            )
        resample = abs(rate - self.rate) > 1e-6 * self.rate
        model_positions = _resample(positions, rate, self.rate) if resample else positions
        batch = torch.from_numpy(model_positions.reshape(len(model_positions), -1, 3)).transpose(0, 1)
        phases, measured = estimate_recording(self.estimator, batch.to(self.device), self.calibration_samples)
        phases, measured = phases.T.double().cpu().numpy(), measured.T.cpu().numpy()
        if resample:
            phases, measured = _on_input_times(phases, measured, self.rate, rate, len(positions))
        shape = positions.shape[:-1]
        self.measured = measured.reshape(shape)
        return phases.reshape(shape)


def _on_input_times(phases: np.ndarray, measured: np.ndarray, rate_model: float, rate: float,
                    length: int) -> tuple[np.ndarray, np.ndarray]:
    """Phases and measured flags ``[T', n]`` at the model's rate mapped onto the input's ``length``
    samples at ``rate``: (cos, sin) interpolated, not the wrapped angle; the last value held."""
    cos_sin = _resample(np.stack([np.cos(phases), np.sin(phases)], -1), rate_model, rate)
    flags = _resample(measured.astype(float), rate_model, rate) > 0.5
    pad = length - len(cos_sin)
    if pad > 0:
        cos_sin = np.concatenate([cos_sin, np.repeat(cos_sin[-1:], pad, 0)])
        flags = np.concatenate([flags, np.repeat(flags[-1:], pad, 0)])
    return np.arctan2(cos_sin[:length, ..., 1], cos_sin[:length, ..., 0]), flags[:length]
