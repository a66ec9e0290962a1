"""Estimate the phase of a recording, causally, sample by sample.

    python -m phase_rl.estimate input=FILE output=OUT.csv [marker=NAME] [checkpoint=PATH]
                                [calibration.samples=200] [unit=mm] [rate=100]

Reads one marker of a Vicon Nexus CSV, a Vicon Objects CSV, a C3D file (extra
``phase_rl[c3d]``), a plain CSV (``t,x,y,z`` or ``x,y,z``) or an NPZ (``positions``) and
writes ``t,phase,valid`` with one row per input sample: ``phase`` in radians, NaN during
warm-up (the calibration buffer, then the network's window: about 2.1 s at 100 Hz);
``valid`` is 0 where the phase is extrapolated through a gap (occluded marker) or not yet
available. A recording at another rate is resampled to the estimator's rate and its
phases mapped back; the summary line says so, and which unit was assumed where the file
states none. ``calibration.samples=null`` calibrates on the whole recording (non-causal
calibration, causal estimation: the paper's main setting).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

from phase_rl import cli
from phase_rl.cli import option
from phase_rl.errors import PhaseRLError


@dataclass
class CalibrationOptions:
    samples: int | None = option(200, "buffer of the first samples the calibration is fitted on; null: the whole recording")


@dataclass
class EstimateConfig:
    input: str = option("???", "the recording: .csv (Vicon Nexus, Objects, plain), .c3d or .npz")
    output: str = option("???", "the CSV to write (t,phase,valid); its folder is created if missing")
    marker: str | None = option(None, "the marker (or rigid body) to read; needed when the file holds several")
    unit: str | None = option(None, "mm, cm or m, for a file that states none (plain CSV: mm; NPZ: m)")
    rate: float | None = option(None, "sampling rate (Hz) of a file that states none (x,y,z CSV, NPZ without rate)")
    checkpoint: str | None = option(None, "estimator checkpoint; null: the one shipped with phase_rl")
    calibration: CalibrationOptions = field(default_factory=CalibrationOptions)


COMMAND = cli.Command(
    "estimate",
    __doc__,
    EstimateConfig,
    examples=(
        "python -m phase_rl.estimate input=tests/data/vicon_nexus_trajectories.csv output=han1.csv marker=HAN1",
        "python -m phase_rl.estimate input=tests/data/objects_export.csv output=hand.csv marker=right_hand",
        "python -m phase_rl.estimate input=walk.npz output=walk.csv unit=mm calibration.samples=null",
    ),
)


def parse(argv: list[str]) -> EstimateConfig:
    cfg = cli.parse(COMMAND, argv)
    if cfg.calibration.samples is not None and cfg.calibration.samples < 2:
        raise PhaseRLError(f"calibration.samples={cfg.calibration.samples}: must be >= 2 (or null: the whole recording)")
    if cfg.rate is not None and not cfg.rate > 0:
        raise PhaseRLError(f"rate={cfg.rate}: must be positive")
    return cfg


def check(cfg: EstimateConfig) -> tuple[Path, list[str]]:
    """Everything that can be checked before numpy, the recording and torch: the input, the
    output, the checkpoint and the C3D extra. Returns the input path and notes for the summary."""
    path = cli.check_input("input", cfg.input)
    if path.suffix.lower() == ".c3d":
        cli.require(["ezc3d"], "reading a .c3d file", "c3d")
    notes = [cli.check_output("output", cfg.output, inputs=[path])]
    cli.check_checkpoint("checkpoint", cfg.checkpoint)
    return path, [note for note in notes if note]


def _read(cfg: EstimateConfig, path: Path):
    """The marker's trajectory, checked for a plausible scale; and a note on the other markers."""
    from phase_rl.data.recordings import check_scale, list_markers, read_recording

    trajectory = check_scale(read_recording(path, marker=cfg.marker, unit=cfg.unit, rate=cfg.rate).require_data())
    others = [m for m in list_markers(path) if m != trajectory.marker]
    note = None
    if others:
        shown = ", ".join(others[:6]) + (f", ... ({len(others)})" if len(others) > 6 else "")
        what = "object" if trajectory.extra.get("format") == "objects" else "marker"
        note = f"{len(others)} other {what}{'s' if len(others) > 1 else ''} not read ({shown}; one per call: marker=)"
    return trajectory, note


def _unit_note(trajectory) -> str | None:
    extra = trajectory.extra
    if extra.get("unit_from") != "default":
        return None
    return f"unit {extra.get('unit')} assumed (the file states none; unit= to change)"


def _phases(cfg: EstimateConfig, path: Path, trajectory):
    """Phases and measured flags ``[T]`` on the recording's time axis."""
    from phase_rl.modules.lstm import TrainedEstimator
    from phase_rl.serving.online import OnlinePhaseEstimator
    from phase_rl.serving.step import estimate_offline

    estimator = TrainedEstimator.load(cfg.checkpoint)
    samples = cfg.calibration.samples
    if samples is None:
        if abs(trajectory.rate - estimator.rate) > 1e-6:
            raise PhaseRLError(f"{path}: calibration.samples=null needs a recording at {estimator.rate:g} Hz")
        import torch

        phases, measured = estimate_offline(estimator, torch.from_numpy(trajectory.positions)[None], None)
        return phases[0].double().numpy(), measured[0].numpy(), estimator.rate
    online = OnlinePhaseEstimator(estimator, calibration_samples=samples)
    at_model_rate = int((len(trajectory) - 1) / trajectory.rate * online.rate) + 1
    if at_model_rate < online.warmup:
        raise PhaseRLError(
            f"{path}{':' + trajectory.marker if trajectory.marker else ''}: recording too short: "
            f"{trajectory.duration:.2f} s, shorter than the warm-up of {online.warmup} samples at {online.rate:g} Hz "
            f"({online.warmup / online.rate:.2f} s: calibration.samples={samples} + the window)"
        )
    return online.estimate(trajectory), online.measured, online.rate


def estimate_file(cfg: EstimateConfig) -> str:
    """Run the estimator on ``cfg.input`` and write ``cfg.output``; returns the summary line."""
    path, notes = check(cfg)
    trajectory, others = _read(cfg, path)
    phases, measured, model_rate = _phases(cfg, path, trajectory)

    import numpy as np

    from phase_rl.run import atomic_write_text

    rows = "\n".join(
        f"{t:.6f},{'nan' if np.isnan(p) else f'{p:.6f}'},{int(m)}" for t, p, m in zip(trajectory.times, phases, measured)
    )
    atomic_write_text(Path(cfg.output), "t,phase,valid\n" + rows + "\n")
    first = np.flatnonzero(np.isfinite(phases))
    start = f"first phase at {trajectory.times[first[0]]:.2f} s" if len(first) else f"no phase ({path.name} too short)"
    gaps = int((np.isfinite(phases) & ~measured).sum())
    if abs(trajectory.rate - model_rate) > 1e-6 * model_rate:
        notes.append(f"resampled {trajectory.rate:g} Hz -> {model_rate:g} Hz for the estimator, phases mapped back")
    notes += [note for note in (_unit_note(trajectory), others) if note]
    return (
        f"{cfg.output}: {len(phases)} samples at {trajectory.rate:g} Hz from {path.name}"
        f"{':' + trajectory.marker if trajectory.marker else ''}, {start}, {gaps} samples extrapolated through gaps"
        + "".join(f"; {note}" for note in notes)
    )


def main(argv: list[str] | None = None) -> int:
    return cli.main(COMMAND, lambda args: estimate_file(parse(args)), argv)


if __name__ == "__main__":
    sys.exit(main())
