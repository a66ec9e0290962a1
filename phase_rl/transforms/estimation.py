"""The phase-estimation chain as TorchRL transforms: what the paper's block diagram draws.

    phase [B, M] -> MotionSynthesis -> position [B, M, 3]
                 -> CalibrationBuffer -> position_cal, calibrated, calibration_rotation,
                                         calibration_samples, calibration_statistics
                 -> PhaseEstimator -> phase_est, phase_est_valid [B, M]

Each one wraps the project's single implementation of its computation
(``phase_rl.signal.motion``, ``phase_rl.signal.calibration``, ``phase_rl.serving``). They
talk only through tensordict keys, so they work on any env that emits a ``phase`` key
(or whatever ``in_key`` names), and a tensordict may be cloned between them. Their per-env
state is the module's extra state (``get_extra_state`` / ``set_extra_state``): it travels
with ``env.state_dict()`` and comes back with ``env.load_state_dict()``. Partial resets
follow TorchRL's ``_reset`` mask; only the reset envs forget.

    >>> from torchrl.envs import TransformedEnv, Compose
    >>> from phase_rl.modules.lstm import TrainedEstimator
    >>> from phase_rl.transforms import MotionSynthesis, CalibrationBuffer, PhaseEstimator
    >>> chain = Compose(MotionSynthesis(alpha, beta, noise_m=1e-4, seed=0),
    ...                 CalibrationBuffer(samples=3),
    ...                 PhaseEstimator(TrainedEstimator.load()))
    >>> env = TransformedEnv(my_phase_env, chain)   # any EnvBase with a "phase" [B, M] key
"""

from __future__ import annotations

import copy

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _get_reset

from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.backends import step_function
from phase_rl.signal.calibration import Calibration
from phase_rl.signal.features import buffer_statistics, running_start
from phase_rl.signal.motion import motion_from_phase
from phase_rl.transforms.seeding import (
    generator_on,
    restored_generator,
    saved_generator,
)


def reset_rows(tensordict: TensorDictBase | None, batch_shape: torch.Size, device) -> torch.Tensor:
    """``[B]`` bool: the envs being reset (TorchRL's ``_reset`` mask; all of them without one)."""
    if tensordict is None:
        return torch.ones(batch_shape, dtype=torch.bool, device=device)
    return _get_reset("_reset", tensordict).reshape(batch_shape).to(device)


class _PerSampleTransform(Transform):
    """A transform applied to every sample, on reset and on step alike, whose per-env state is
    its extra state (:meth:`state_names` lists the attributes; a generator is saved as its state)."""

    state_names: tuple[str, ...] = ()

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # Only the reset envs see their first sample; the others keep their state (TorchRL
        # keeps their previous outputs when it merges a partial reset).
        mask = reset_rows(tensordict, tensordict_reset.batch_size, tensordict_reset.device)
        self.reset_state(mask, tensordict_reset)
        return self.advance(tensordict_reset, mask)

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.advance(tensordict, None)

    def advance(self, tensordict: TensorDictBase, rows: torch.Tensor | None) -> TensorDictBase:
        """Process one sample; only the envs in ``rows [B]`` (None: all) update their state."""
        raise NotImplementedError

    def reset_state(self, mask: torch.Tensor, tensordict: TensorDictBase) -> None:
        """Forget what the envs in ``mask [B]`` remember."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def get_extra_state(self) -> dict:
        return {name: (saved_generator(value) if isinstance(value, torch.Generator) else copy.deepcopy(value))
                for name, value in ((name, getattr(self, name)) for name in self.state_names)}

    def set_extra_state(self, state: dict) -> None:
        for name, value in state.items():
            is_generator = isinstance(value, dict) and "generator_state" in value
            setattr(self, name, restored_generator(value) if is_generator else copy.deepcopy(value))

    @staticmethod
    def _add_spec(observation_spec: Composite, key: str, shape, dtype=torch.float32) -> None:
        spec = Binary if dtype is torch.bool else Unbounded
        observation_spec[key] = spec(shape=shape, dtype=dtype, device=observation_spec.device)


class _PhaseOutput(_PerSampleTransform):
    """An estimator of ``[B, M]`` phases from ``in_keys[0] [B, M, 3]``: writes ``out_keys[0]``
    (0 where there is no estimate) and ``out_keys[1]`` (whether there is one)."""

    def _write_phase(self, tensordict: TensorDictBase, phase: torch.Tensor) -> TensorDictBase:
        tensordict.set(self.out_keys[0], torch.nan_to_num(phase, nan=0.0))
        tensordict.set(self.out_keys[1], torch.isfinite(phase))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec[self.in_keys[0]].shape[:-1]
        self._add_spec(observation_spec, self.out_keys[0], shape)
        self._add_spec(observation_spec, self.out_keys[1], shape, torch.bool)
        return observation_spec


class MotionSynthesis(_PerSampleTransform):
    """``position [B, M, 3]`` (metres) from ``phase [B, M]`` with the paper's synthesis equation
    (``phase_rl.signal.motion.motion_from_phase``), its noise drawn from a generator seeded ``seed``.
    ``waveform [M, 2, K]``: human-like strokes instead of the ellipse (``stroke_from_phase``)."""

    state_names = ("generator",)

    def __init__(self, alpha: torch.Tensor, beta: torch.Tensor, noise_m: float, seed: int = 0,
                 in_key: str = "phase", out_key: str = "position", waveform: torch.Tensor | None = None):
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.register_buffer("alpha", torch.as_tensor(alpha, dtype=torch.float32))
        self.register_buffer("beta", torch.as_tensor(beta, dtype=torch.float32))
        self.register_buffer("waveform", None if waveform is None else torch.as_tensor(waveform, dtype=torch.float32))
        self.noise_m = float(noise_m)
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    def generator_on(self, device: torch.device) -> torch.Generator:
        """The noise's generator, on ``device`` (CompiledDecision draws from it too)."""
        self.generator = generator_on(self.generator, self.seed, device)
        return self.generator

    def advance(self, tensordict: TensorDictBase, rows: torch.Tensor | None) -> TensorDictBase:
        phase = tensordict.get(self.in_keys[0])
        self.generator_on(phase.device)
        tensordict.set(self.out_keys[0], motion_from_phase(phase.float(), self.alpha, self.beta, self.noise_m, self.generator,
                                                          self.waveform))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._add_spec(observation_spec, self.out_keys[0], (*observation_spec[self.in_keys[0]].shape, 3))
        return observation_spec


class CalibrationBuffer(_PerSampleTransform):
    """Collects the first ``samples`` positions of each oscillator, fits centre + rotation on
    them (``Calibration.fit``, as offline) and applies it to every later sample.

    Writes ``position_cal [B, M, 3]`` (NaN while the buffer fills), ``calibrated [B, M]``
    (the buffer is full), ``calibration_rotation [B, M, 3, 3]``, ``calibration_samples
    [B, M]`` (what the calibration is worth: ``samples``, the one place the length lives;
    PhaseEstimator reads it) and ``calibration_statistics [B, M, 4]`` (float64, the calibrated
    buffer's :func:`phase_rl.signal.features.buffer_statistics`, which the estimator's running
    amplitudes start from).
    """

    state_names = ("buffer", "count", "calibration", "ready", "rotation", "all_full", "samples_out", "statistics")

    def __init__(self, samples: int = 3, in_key: str = "position", out_key: str = "position_cal",
                 flag_key: str = "calibrated", rotation_key: str = "calibration_rotation",
                 samples_key: str = "calibration_samples", statistics_key: str = "calibration_statistics"):
        if samples < 2:
            raise ValueError(f"CalibrationBuffer: samples must be >= 2, got {samples}")
        super().__init__(in_keys=[in_key], out_keys=[out_key, flag_key, rotation_key, samples_key, statistics_key])
        self.samples = int(samples)
        self.buffer = self.count = self.calibration = None
        self.ready = self.rotation = None  # [B, M] buffer full; [B, M, 3, 3] float32 rotations
        self.all_full = False
        self.samples_out = None  # [B, M] int64, all ``samples`` (one tensor, written every step)
        self.statistics = None  # [B, M, 4] float64, the buffers' statistics (0 until full)

    def reset_state(self, mask: torch.Tensor, tensordict: TensorDictBase) -> None:
        position = tensordict.get(self.in_keys[0])
        shape, dev = position.shape, position.device  # the state lives on the td's device
        if self.buffer is None or self.buffer.shape[:-2] != shape[:-1] or self.buffer.device != dev:
            self.buffer = torch.full((*shape[:-1], self.samples, 3), float("nan"), dtype=torch.float64, device=dev)
            self.count = torch.zeros(shape[:-1], dtype=torch.long, device=dev)
            eye = torch.eye(3, dtype=torch.float64, device=dev).expand(*shape[:-1], 3, 3)
            self.calibration = Calibration(torch.zeros(*shape[:-1], 3, dtype=torch.float64, device=dev), eye.clone(),
                                           torch.zeros(shape[:-1], dtype=torch.float64, device=dev))
            self.samples_out = torch.full_like(self.count, self.samples)
            self.statistics = torch.zeros(*shape[:-1], 4, dtype=torch.float64, device=dev)
        mask = mask.to(dev)
        self.count[mask] = 0
        self.statistics[mask] = 0.0
        self.buffer[mask] = float("nan")
        self.all_full = False
        self.ready = self.count >= self.samples
        self.rotation = self.calibration.rotation.float()

    def advance(self, tensordict: TensorDictBase, rows: torch.Tensor | None) -> TensorDictBase:
        if self.buffer is None:
            self.reset_state(reset_rows(None, tensordict.batch_size, tensordict.device), tensordict)
        position = tensordict.get(self.in_keys[0]).double()
        if not self.all_full:  # (once every buffer is full, until a reset, a sample only needs applying)
            self._fill(position, rows)
        calibrated = self.calibration.apply(position)
        if not self.all_full:
            calibrated = torch.where(self.ready.unsqueeze(-1), calibrated, torch.full_like(calibrated, float("nan")))
        tensordict.set(self.out_keys[0], calibrated.float())
        tensordict.set(self.out_keys[1], self.ready)
        tensordict.set(self.out_keys[2], self.rotation)
        tensordict.set(self.out_keys[3], self.samples_out)
        tensordict.set(self.out_keys[4], self.statistics)
        return tensordict

    def _fill(self, position: torch.Tensor, rows: torch.Tensor | None) -> None:
        """Add the sample to the buffers still filling (of the envs in ``rows``); fit the full ones."""
        filling = self.count < self.samples
        if rows is not None:
            filling = filling & rows.unsqueeze(-1)
        rows = filling.nonzero(as_tuple=True)
        self.buffer[rows + (self.count[filling],)] = position[filling]
        self.count = self.count + filling.long()
        just_full = filling & (self.count == self.samples)
        if just_full.any():
            fitted = Calibration.fit(self.buffer[just_full])
            self.calibration.centre[just_full] = fitted.centre
            self.calibration.rotation[just_full] = fitted.rotation
            self.calibration.variance_share[just_full] = fitted.variance_share
            self.rotation = self.calibration.rotation.float()
            self.statistics[just_full] = buffer_statistics(fitted.apply(self.buffer[just_full]))
        self.ready = self.count >= self.samples
        self.all_full = bool(self.ready.all())

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec[self.in_keys[0]].shape
        self._add_spec(observation_spec, self.out_keys[0], shape)
        self._add_spec(observation_spec, self.out_keys[1], shape[:-1], torch.bool)
        self._add_spec(observation_spec, self.out_keys[2], (*shape, 3))
        self._add_spec(observation_spec, self.out_keys[3], shape[:-1], torch.int64)
        self._add_spec(observation_spec, self.out_keys[4], (*shape[:-1], 4), torch.float64)
        return observation_spec


class PhaseEstimator(_PhaseOutput):
    """Runs the trained estimator on every sample of every oscillator (no gradients).

    Reads what a CalibrationBuffer writes (``position_cal``, ``calibrated``,
    ``calibration_rotation``, ``calibration_samples``, ``calibration_statistics``) and writes ``phase_est [B, M]`` and
    ``phase_est_valid [B, M]``. Before an oscillator's first estimate (calibration buffer +
    one window: ``l + w`` samples) ``phase_est`` is 0 and ``phase_est_valid`` is False;
    through a gap it is extrapolated (``phase_rl.serving.step``). ``backend``: ``torch``,
    ``compile`` or ``onnxruntime`` (``phase_rl.serving.backends.step_function``).
    """

    state_names = ("state", "_state_of", "framed")

    def __init__(self, estimator: TrainedEstimator, in_key: str = "position_cal", out_key: str = "phase_est",
                 flag_key: str = "calibrated", rotation_key: str = "calibration_rotation",
                 samples_key: str = "calibration_samples", statistics_key: str = "calibration_statistics",
                 backend: str = "torch"):
        super().__init__(in_keys=[in_key, flag_key, rotation_key, samples_key, statistics_key],
                         out_keys=[out_key, f"{out_key}_valid"])
        self.estimator = estimator.eval()
        self.step = step_function(self.estimator, str(backend))  # estimator_step: eager, compiled or onnxruntime
        self.state = None  # the backend's state of the B x M oscillators
        self._state_of = None  # (oscillators, device) of that state
        self.framed = None  # [B, M] the calibration flags when the state took its rotations (None: take them)

    def reset_state(self, mask: torch.Tensor, tensordict: TensorDictBase) -> None:
        calibrated = tensordict.get(self.in_keys[0])
        shape, dev = calibrated.shape[:-1], calibrated.device
        samples = tensordict.get(self.in_keys[3]).reshape(-1)  # the buffer's l, per oscillator
        if next(self.estimator.parameters()).device != dev:
            self.estimator.to(dev)  # the network runs where the td is (cfg.device loads it there already)
        if self.state is None or self._state_of != (shape.numel(), str(dev)):
            self.state = self.step.initial(shape.numel(), dev, samples)
            self._state_of = (shape.numel(), str(dev))
            self.framed = None
        rows = mask.to(dev).unsqueeze(-1).expand(shape).reshape(-1)
        self.state = self.step.reset_where(self.state, rows, samples)
        if self.framed is not None:  # the next sample takes the rotations in force; the reset buffers are empty
            self.framed = self.framed & ~rows.view_as(self.framed)

    def advance(self, tensordict: TensorDictBase, rows: torch.Tensor | None) -> TensorDictBase:
        calibrated = tensordict.get(self.in_keys[0])
        if self.state is None:
            self.reset_state(reset_rows(None, tensordict.batch_size, tensordict.device), tensordict)
        flags = tensordict.get(self.in_keys[1])
        if self.framed is None or not torch.equal(flags, self.framed):  # a buffer filled, or a reset
            filled = flags if self.framed is None else flags & ~self.framed
            start = running_start(tensordict.get(self.in_keys[4]).reshape(-1, 4), tensordict.get(self.in_keys[3]).reshape(-1),
                                  self.estimator.rate, self.estimator.config.features)
            self.state = self.step.with_frame(self.state, tensordict.get(self.in_keys[2]).reshape(-1, 3, 3), start,
                                              filled.reshape(-1))
            self.framed = flags.clone()
        phase, _, state = self.step(self.state, calibrated.reshape(-1, 3))
        if rows is None:
            self.state = state
        else:
            self.state = self.step.update_where(self.state, rows.unsqueeze(-1).expand(calibrated.shape[:-1]).reshape(-1), state)
        return self._write_phase(tensordict, phase.reshape(calibrated.shape[:-1]))
