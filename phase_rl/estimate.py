"""Estimate the phase of a recording, causally, sample by sample.

    python -m phase_rl.estimate input=FILE output=OUT.csv [marker=NAME] [checkpoint=PATH]
                                [calibration.samples=200] [unit=mm] [rate=100]

Writes ``t,phase,valid`` with one row per input sample: ``phase`` in radians, NaN during
warm-up (the calibration buffer); ``valid`` is 0 where the phase is extrapolated through a
gap (occluded marker) or not yet available. ``calibration.samples=null`` calibrates on the
whole recording (non-causal calibration, causal estimation: the paper's main setting).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from phase_rl.errors import PhaseRLError, run_command
from phase_rl.run import atomic_write_text


@dataclass
class CalibrationOptions:
    samples: int | None = 200  # buffer of the first l samples; null: the whole recording


@dataclass
class EstimateConfig:
    input: str = "???"
    output: str = "???"
    marker: str | None = None
    unit: str | None = None
    rate: float | None = None
    checkpoint: str | None = None
    calibration: CalibrationOptions = field(default_factory=CalibrationOptions)


def parse(argv: list[str]) -> EstimateConfig:
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(EstimateConfig), OmegaConf.from_dotlist(argv))
        for key in ("input", "output"):
            if OmegaConf.is_missing(cfg, key):
                raise PhaseRLError(f"missing {key}=...; usage: python -m phase_rl.estimate input=FILE output=OUT.csv")
        return OmegaConf.to_object(cfg)
    except OmegaConfBaseException as error:
        raise PhaseRLError(str(error).splitlines()[0]) from None


def estimate_file(cfg: EstimateConfig) -> str:
    """Run the estimator on ``cfg.input`` and write ``cfg.output``; returns the summary line."""
    from phase_rl.data.recordings import read_recording
    from phase_rl.modules.lstm import TrainedEstimator
    from phase_rl.serving.online import OnlinePhaseEstimator
    from phase_rl.serving.step import estimate_offline

    path = Path(cfg.input)
    if not path.exists():
        raise PhaseRLError(f"input={cfg.input}: no such file")
    trajectory = read_recording(path, marker=cfg.marker, unit=cfg.unit, rate=cfg.rate).require_data()
    estimator = TrainedEstimator.load(cfg.checkpoint)
    samples = cfg.calibration.samples
    if samples is None:
        if abs(trajectory.rate - estimator.rate) > 1e-6:
            raise PhaseRLError(f"{path}: calibration.samples=null needs a recording at {estimator.rate:g} Hz")
        import torch

        phases, measured = estimate_offline(estimator, torch.from_numpy(trajectory.positions)[None], None)
        phases, measured = phases[0].double().numpy(), measured[0].numpy()
    else:
        online = OnlinePhaseEstimator(estimator, calibration_samples=samples)
        phases = online.estimate(trajectory)
        measured = online.measured
    rows = "\n".join(
        f"{t:.6f},{'nan' if np.isnan(p) else f'{p:.6f}'},{int(m)}" for t, p, m in zip(trajectory.times, phases, measured)
    )
    atomic_write_text(Path(cfg.output), "t,phase,valid\n" + rows + "\n")
    first = np.flatnonzero(np.isfinite(phases))
    start = f"first phase at {trajectory.times[first[0]]:.2f} s" if len(first) else "no phase (recording too short)"
    gaps = int((np.isfinite(phases) & ~measured).sum())
    return (
        f"{cfg.output}: {len(phases)} samples at {trajectory.rate:g} Hz from {path.name}"
        f"{':' + trajectory.marker if trajectory.marker else ''}, {start}, {gaps} samples extrapolated through gaps"
    )


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda args: estimate_file(parse(args)), argv)


if __name__ == "__main__":
    sys.exit(main())
