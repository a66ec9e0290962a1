"""The phase-estimation chain as TorchRL transforms: what the paper's block diagram draws.

    phase [B, M] -> MotionSynthesis -> position [B, M, 3]
                 -> CalibrationBuffer -> position_cal [B, M, 3]
                 -> PhaseEstimator -> phase_est [B, M]

Each one wraps the project's single implementation of its computation
(``phase_rl.signal.motion``, ``phase_rl.signal.calibration``, ``phase_rl.serving``),
keeps its per-oscillator state in the transform, and resets only the envs named by the
``_reset`` mask.
"""

from __future__ import annotations

from pathlib import Path

import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs.transforms import Transform

from phase_rl.errors import PhaseRLError
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.backends import step_function
from phase_rl.signal.calibration import Calibration
from phase_rl.signal.motion import motion_from_phase, reference_parameters
from phase_rl.transforms.seeding import generator_on, noise_seed


def reset_mask(tensordict: TensorDictBase | None, batch_shape: torch.Size, device) -> torch.Tensor:
    """``[B]`` bool: the envs being reset (all of them when no ``_reset`` mask is given)."""
    mask = None if tensordict is None else tensordict.get("_reset", None)
    if mask is None:
        return torch.ones(batch_shape, dtype=torch.bool, device=device)
    return mask.reshape(batch_shape)


class _PerSampleTransform(Transform):
    """A transform applied to every sample, on reset and on step alike."""

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # Only the reset envs see their first sample; the others keep their state (TorchRL
        # keeps their previous outputs when it merges a partial reset).
        mask = reset_mask(tensordict, tensordict_reset.batch_size, tensordict_reset.device)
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

    @staticmethod
    def _add_spec(observation_spec: Composite, key: str, shape, dtype=torch.float32) -> None:
        spec = Binary if dtype is torch.bool else Unbounded
        observation_spec[key] = spec(shape=shape, dtype=dtype, device=observation_spec.device)


class MotionSynthesis(_PerSampleTransform):
    """``position [B, M, 3]`` (metres) from ``phase [B, M]`` with the paper's synthesis equation."""

    def __init__(self, alpha: torch.Tensor, beta: torch.Tensor, noise_m: float, seed: int = 0,
                 in_key: str = "phase", out_key: str = "position"):
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.register_buffer("alpha", torch.as_tensor(alpha, dtype=torch.float32))
        self.register_buffer("beta", torch.as_tensor(beta, dtype=torch.float32))
        self.noise_m = float(noise_m)
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(seed)

    def generator_on(self, device: torch.device) -> torch.Generator:
        """The noise's generator, on ``device`` (CompiledDecision draws from it too)."""
        self.generator = generator_on(self.generator, self.seed, device)
        return self.generator

    def advance(self, tensordict: TensorDictBase, rows: torch.Tensor | None) -> TensorDictBase:
        phase = tensordict.get(self.in_keys[0])
        self.generator_on(phase.device)
        tensordict.set(self.out_keys[0], motion_from_phase(phase.float(), self.alpha, self.beta, self.noise_m, self.generator))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._add_spec(observation_spec, self.out_keys[0], (*observation_spec[self.in_keys[0]].shape, 3))
        return observation_spec


class CalibrationBuffer(_PerSampleTransform):
    """Collects the first ``samples`` positions of each oscillator, fits centre + rotation on
    them (``Calibration.fit``, as offline) and applies it to every later sample.

    ``position_cal`` is NaN while the buffer fills; ``calibrated [B, M]`` flags the rest.
    """

    def __init__(self, samples: int = 3, in_key: str = "position", out_key: str = "position_cal",
                 flag_key: str = "calibrated", rotation_key: str = "calibration_rotation"):
        if samples < 2:
            raise ValueError(f"transforms.calibration_samples must be >= 2, got {samples}")
        super().__init__(in_keys=[in_key], out_keys=[out_key, flag_key, rotation_key])
        self.samples = int(samples)
        self.buffer = self.count = self.calibration = None
        self.ready = self.rotation = None  # [B, M] buffer full; [B, M, 3, 3] float32 rotations
        self.all_full = False

    def reset_state(self, mask: torch.Tensor, tensordict: TensorDictBase) -> None:
        position = tensordict.get(self.in_keys[0])
        shape, dev = position.shape, position.device  # the state lives on the td's device
        if self.buffer is None or self.buffer.shape[:-2] != shape[:-1] or self.buffer.device != dev:
            self.buffer = torch.full((*shape[:-1], self.samples, 3), float("nan"), dtype=torch.float64, device=dev)
            self.count = torch.zeros(shape[:-1], dtype=torch.long, device=dev)
            eye = torch.eye(3, dtype=torch.float64, device=dev).expand(*shape[:-1], 3, 3)
            self.calibration = Calibration(torch.zeros(*shape[:-1], 3, dtype=torch.float64, device=dev), eye.clone(),
                                           torch.zeros(shape[:-1], dtype=torch.float64, device=dev))
        mask = mask.to(dev)
        self.count[mask] = 0
        self.buffer[mask] = float("nan")
        self.all_full = False
        self.ready = self.count >= self.samples
        self.rotation = self.calibration.rotation.float()

    def advance(self, tensordict: TensorDictBase, rows: torch.Tensor | None) -> TensorDictBase:
        if self.buffer is None:
            self.reset_state(reset_mask(None, tensordict.batch_size, tensordict.device), tensordict)
        position = tensordict.get(self.in_keys[0]).double()
        if not self.all_full:  # (once every buffer is full, until a reset, a sample only needs applying)
            self._fill(position, rows)
        calibrated = self.calibration.apply(position)
        if not self.all_full:
            calibrated = torch.where(self.ready.unsqueeze(-1), calibrated, torch.full_like(calibrated, float("nan")))
        tensordict.set(self.out_keys[0], calibrated.float())
        tensordict.set(self.out_keys[1], self.ready)
        tensordict.set(self.out_keys[2], self.rotation)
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
        self.ready = self.count >= self.samples
        self.all_full = bool(self.ready.all())

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec[self.in_keys[0]].shape
        self._add_spec(observation_spec, self.out_keys[0], shape)
        self._add_spec(observation_spec, self.out_keys[1], shape[:-1], torch.bool)
        self._add_spec(observation_spec, self.out_keys[2], (*shape, 3))
        return observation_spec


class PhaseEstimator(_PerSampleTransform):
    """Runs the trained estimator on every sample of every oscillator (no gradients).

    Writes ``phase_est [B, M]`` and ``phase_est_valid [B, M]``. Before an oscillator's
    first estimate (calibration buffer + one window: ``l + w`` samples) ``phase_est`` is 0
    and ``phase_est_valid`` is False; through a gap it is extrapolated (see estimator.py).
    """

    def __init__(self, estimator: TrainedEstimator, calibration_samples: int, in_key: str = "position_cal",
                 out_key: str = "phase_est", rotation_key: str = "calibration_rotation", backend: str = "torch"):
        super().__init__(in_keys=[in_key, rotation_key], out_keys=[out_key, f"{out_key}_valid"])
        self.estimator = estimator.eval()
        self.calibration_samples = int(calibration_samples)  # the CalibrationBuffer's l: what its calibration is worth
        self.step = step_function(self.estimator, backend)  # estimator_step: eager, compiled or through onnxruntime
        self.state = None  # the backend's state of the B x M oscillators
        self._state_of = None  # (rows, device) of that state
        self.frame = None  # the calibration rotations the state holds (the tensor CalibrationBuffer wrote)

    def reset_state(self, mask: torch.Tensor, tensordict: TensorDictBase) -> None:
        calibrated = tensordict.get(self.in_keys[0])
        shape, dev = calibrated.shape[:-1], calibrated.device
        if next(self.estimator.parameters()).device != dev:
            self.estimator.to(dev)  # the network runs where the td is (cfg.device loads it there already)
        if self.state is None or self._state_of != (shape.numel(), dev):
            self.state = self.step.initial(shape.numel(), dev, self.calibration_samples)
            self._state_of = (shape.numel(), dev)
        rows = mask.to(dev).unsqueeze(-1).expand(shape).reshape(-1)
        self.state = self.step.reset_where(self.state, rows, self.calibration_samples)
        self.frame = None

    def advance(self, tensordict: TensorDictBase, rows: torch.Tensor | None) -> TensorDictBase:
        calibrated = tensordict.get(self.in_keys[0])
        if self.state is None:
            self.reset_state(reset_mask(None, tensordict.batch_size, tensordict.device), tensordict)
        frame = tensordict.get(self.in_keys[1])
        if frame is not self.frame:  # (CalibrationBuffer writes new rotations only when a buffer fills)
            self.state = self.step.with_frame(self.state, frame.reshape(-1, 3, 3))
            self.frame = frame
        phase, _, state = self.step(self.state, calibrated.reshape(-1, 3))
        if rows is None:
            self.state = state
        else:
            self.state = self.step.update_where(self.state, rows.unsqueeze(-1).expand(calibrated.shape[:-1]).reshape(-1), state)
        phase = phase.reshape(calibrated.shape[:-1])
        tensordict.set(self.out_keys[0], torch.nan_to_num(phase, nan=0.0))
        tensordict.set(self.out_keys[1], torch.isfinite(phase))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = observation_spec[self.in_keys[0]].shape[:-1]
        self._add_spec(observation_spec, self.out_keys[0], shape)
        self._add_spec(observation_spec, self.out_keys[1], shape, torch.bool)
        return observation_spec


NOISE_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}


def reference_trajectory(cfg: DictConfig) -> torch.Tensor:
    """Positions ``[T, 3]`` of ``cfg.transforms.motion.reference``: a recording path or ``<split>:<index>``."""
    reference = str(cfg.transforms.motion.reference)
    split, _, index = reference.partition(":")
    if split in ("train", "val", "test") and index.isdigit():
        from phase_rl.data.dataset import load_dataset, split_dataset

        trajectories = split_dataset(load_dataset(cfg.data), cfg.data.split)[split]
        if int(index) >= len(trajectories):
            raise PhaseRLError(f"transforms.motion.reference: {reference!r}, but {split} has {len(trajectories)} trajectories")
        return torch.from_numpy(trajectories[int(index)].positions)
    from phase_rl.data.recordings import read_recording

    if not Path(reference).exists():
        raise PhaseRLError(f"transforms.motion.reference: {reference!r} is neither <split>:<index> nor an existing file")
    return torch.from_numpy(read_recording(reference, marker=cfg.data.marker, unit=cfg.data.unit).require_data().positions)


def estimation_transforms(cfg: DictConfig, seed: int) -> list[Transform]:
    """MotionSynthesis -> CalibrationBuffer -> PhaseEstimator, as ``cfg.transforms`` sets them,
    for an env seeded ``seed`` (the motion's noise is its ``"motion"`` stream, ``noise_seed``)."""
    motion = cfg.transforms.motion
    if motion.noise_unit not in NOISE_UNITS:
        raise PhaseRLError(f"transforms.motion.noise_unit: {motion.noise_unit!r}, expected one of {list(NOISE_UNITS)}")
    alpha, beta = reference_parameters(reference_trajectory(cfg))
    from phase_rl.envs.kuramoto import resolve_device

    # loaded on cfg.device; PhaseEstimator moves it to the td's device if make_env used another
    estimator = TrainedEstimator.load(cfg.transforms.checkpoint, resolve_device(cfg.device))
    return [
        MotionSynthesis(alpha, beta, motion.noise * NOISE_UNITS[motion.noise_unit], seed=noise_seed(seed, "motion")),
        CalibrationBuffer(cfg.transforms.calibration_samples),
        PhaseEstimator(estimator, cfg.transforms.calibration_samples, backend=cfg.transforms.backend),
    ]
