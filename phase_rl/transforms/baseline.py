"""A classical phase estimator in the loop, in the LSTM's place (``transforms=phase_portrait``).

:class:`BaselineEstimator` reads what a CalibrationBuffer writes and writes what a
PhaseEstimator writes, so that the same chain (calibration buffer, hold until observed,
sync observation) runs with either estimator. It feeds each oscillator's calibrated position
along the calibrated axis, sample by sample, to the streaming phase portrait
(:class:`phase_rl.signal.portrait_stream.PhasePortraitStream`), which equals
:func:`phase_rl.signal.baselines.phase_portrait` run on the whole history.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from phase_rl.signal.portrait_stream import PhasePortraitStream
from phase_rl.transforms.estimation import _PhaseOutput, reset_rows

STREAMING_BASELINES = {"phase_portrait": PhasePortraitStream}


class BaselineEstimator(_PhaseOutput):
    """``phase_est [B, M]`` and ``phase_est_valid [B, M]`` from ``position_cal [B, M, 3]`` by the
    streaming baseline ``name`` with ``parameters`` (its keyword arguments), at ``rate`` Hz;
    0 / False before its first estimate (the calibration buffer, then the method's warm-up)."""

    state_names = ("stream",)

    def __init__(self, name: str, rate: float, parameters: dict | None = None,
                 in_key: str = "position_cal", out_key: str = "phase_est"):
        if name not in STREAMING_BASELINES:
            raise ValueError(f"BaselineEstimator: no streaming baseline {name!r}; choose from {sorted(STREAMING_BASELINES)}")
        super().__init__(in_keys=[in_key], out_keys=[out_key, f"{out_key}_valid"])
        self.make_stream = STREAMING_BASELINES[name]
        self.rate = float(rate)
        self.parameters = dict(parameters or {})
        self.stream = None  # one row per oscillator of every env, env-major

    def reset_state(self, mask: torch.Tensor, tensordict: TensorDictBase) -> None:
        shape = tensordict.get(self.in_keys[0]).shape[:-1]
        if self.stream is None or self.stream.rows != shape.numel():
            self.stream = self.make_stream(shape.numel(), self.rate, **self.parameters)
        self.stream.reset(mask.cpu().unsqueeze(-1).expand(shape).reshape(-1).numpy())

    def advance(self, tensordict: TensorDictBase, rows: torch.Tensor | None) -> TensorDictBase:
        position = tensordict.get(self.in_keys[0])
        if self.stream is None:
            self.reset_state(reset_rows(None, tensordict.batch_size, tensordict.device), tensordict)
        if rows is not None and not bool(rows.all()):
            raise ValueError("BaselineEstimator: a partial reset (some envs only) is not supported")
        newest = position[..., 0].double().cpu().reshape(-1).numpy()
        phase = torch.from_numpy(self.stream.step(newest)).reshape(position.shape[:-1])
        return self._write_phase(tensordict, phase.to(device=position.device, dtype=torch.float32))
