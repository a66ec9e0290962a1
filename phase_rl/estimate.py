"""Estimate the phase of recordings, causally, as the streaming estimator would sample by sample.

    python -m phase_rl.estimate input=FILE output=OUT.csv [marker=NAME] [checkpoint=PATH]
                                [calibration.samples=200] [unit=mm] [rate=100]
    python -m phase_rl.estimate input=DIR|'GLOB' output=DIR [markers=all|[HAN1,WRI]] ...

Reads one marker of a Vicon Nexus CSV, a Vicon Objects CSV, a C3D file (extra
``phase_rl[c3d]``), a plain CSV (``t,x,y,z`` or ``x,y,z``) or an NPZ (``positions``) and
writes ``t,phase,valid`` with one row per input sample: ``phase`` in radians, NaN during
warm-up (the calibration buffer, then the network's window: about 2.1 s at 100 Hz);
``valid`` is 0 where the phase is extrapolated through a gap (occluded marker) or not yet
available. ``markers=all`` (or a list) estimates several markers of a file at once and writes
``t,phase_<m>,valid_<m>,...``. ``input=`` may be a folder (its .csv, .c3d and .npz files) or a
glob (quoted: ``'trials/*.c3d'``); then ``output=`` is a folder, one CSV per recording named
after it, and a progress bar runs on stderr. Every input is read and checked before the first
phase is estimated. A recording at another rate is resampled to the estimator's rate and its
phases mapped back; the summary line says so, and which unit was assumed where the file
states none. ``calibration.samples=null`` calibrates on the whole recording (non-causal
calibration, causal estimation: the paper's main setting).

The phases are those of ``OnlinePhaseEstimator.step`` sample by sample, computed for the whole
recording at once (``phase_rl.serving.recording``): well under a second for 45 s at 100 Hz.
"""

from __future__ import annotations

import glob
import sys
from dataclasses import dataclass, field
from pathlib import Path

from phase_rl import cli
from phase_rl.cli import option
from phase_rl.errors import PhaseRLError

SUFFIXES = (".csv", ".c3d", ".npz")  # phase_rl.data.recordings.SUPPORTED_SUFFIXES (checked by a test), without numpy


@dataclass
class CalibrationOptions:
    samples: int | None = option(200, "buffer of the first samples the calibration is fitted on; null: the whole recording")


@dataclass
class EstimateConfig:
    input: str = option("???", "the recording (.csv: Vicon Nexus, Objects, plain; .c3d; .npz), a folder of them, or a quoted glob")
    output: str = option("???", "the CSV to write for one file; for a folder or glob, the folder to write one CSV per recording into")
    marker: str | None = option(None, "the marker (or rigid body) to read; needed when the file holds several")
    markers: str | None = option(None, "several markers of each file at once: all, or a list [HAN1,WRI] (columns phase_<m>,valid_<m>)")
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
        "python -m phase_rl.estimate input=tests/data/vicon_nexus_trajectories.csv output=all.csv markers=all",
        "python -m phase_rl.estimate input=tests/data/objects_export.csv output=hand.csv marker=right_hand",
        "python -m phase_rl.estimate input=study/ output=phases/ markers=all",
        "python -m phase_rl.estimate input='study/*.c3d' output=phases/ markers=[HAN1,WRI]",
        "python -m phase_rl.estimate input=walk.npz output=walk.csv unit=mm calibration.samples=null",
    ),
)


@dataclass
class Job:
    """One recording to estimate: where it is read from and written to."""

    path: Path
    output: Path
    notes: list[str] = field(default_factory=list)  # for its summary line


def parse(argv: list[str]) -> EstimateConfig:
    cfg = cli.parse(COMMAND, argv)
    if cfg.calibration.samples is not None and cfg.calibration.samples < 2:
        raise PhaseRLError(f"calibration.samples={cfg.calibration.samples}: must be >= 2 (or null: the whole recording)")
    if cfg.rate is not None and not cfg.rate > 0:
        raise PhaseRLError(f"rate={cfg.rate}: must be positive")
    if cfg.marker is not None and cfg.markers is not None:
        raise PhaseRLError(f"marker={cfg.marker} and markers={cfg.markers}: give one of them")
    if cfg.markers is not None:
        wanted = marker_list(cfg.markers)
        if len(set(wanted)) != len(wanted):
            raise PhaseRLError(f"markers={cfg.markers}: a marker is named twice")
    return cfg


def marker_list(value: str) -> list[str]:
    """``markers=``: ``all`` -> ``[]``, ``[HAN1,WRI]`` or ``HAN1,WRI`` -> the names."""
    if value.strip() == "all":
        return []
    names = [name.strip() for name in value.strip().removeprefix("[").removesuffix("]").split(",")]
    if not all(names):
        raise PhaseRLError(f"markers={value}: all, or a list of names such as [HAN1,WRI]")
    return names


def _is_pattern(value: str) -> bool:
    return any(char in value for char in "*?[")


def input_files(value: str) -> tuple[list[Path], bool]:
    """The recordings ``input=`` names, checked readable, and whether it names several (a folder
    or a glob: then ``output=`` is a folder)."""
    path = Path(value).expanduser()
    if _is_pattern(value):
        files = sorted(Path(p) for p in glob.glob(str(path), recursive=True) if Path(p).is_file())
        if not files:
            raise PhaseRLError(f"input={value}: no file matches")
    elif path.is_dir():
        files = sorted(p for p in path.iterdir()
                       if p.is_file() and p.suffix.lower() in SUFFIXES and not p.name.startswith("."))
        if not files:
            raise PhaseRLError(f"input={value}: no recording ({', '.join(SUFFIXES)}) in this folder")
    else:
        return [cli.check_input("input", value)], False
    for file in files:
        cli.check_input("input", file)
    return files, True


def plan(cfg: EstimateConfig) -> list[Job]:
    """Everything that can be checked before numpy, the recordings and torch: the inputs, the
    outputs, the checkpoint and the C3D extra. Returns the jobs."""
    files, several = input_files(cfg.input)
    if any(file.suffix.lower() == ".c3d" for file in files):
        cli.require(["ezc3d"], "reading a .c3d file", "c3d")
    if not several:
        note = cli.check_output("output", cfg.output, inputs=files)
        jobs = [Job(files[0], Path(cfg.output).expanduser(), [note] if note else [])]
    else:
        jobs = _folder_jobs(cfg.output, files)
    cli.check_checkpoint("checkpoint", cfg.checkpoint)
    return jobs


def _folder_jobs(output: str, files: list[Path]) -> list[Job]:
    """One job per file, writing ``output/<file stem>.csv``; the folder checked writable."""
    folder = Path(output).expanduser()
    if folder.exists() and not folder.is_dir():
        raise PhaseRLError(f"output={output}: is a file; with several inputs (a folder or glob) give a folder")
    jobs, by_name = [], {}
    for file in files:
        target = folder / f"{file.stem}.csv"
        if target in by_name:
            raise PhaseRLError(f"output={output}: {by_name[target]} and {file} would both write {target.name}")
        if target.exists() and target.resolve() == file.resolve():
            raise PhaseRLError(f"output={output}: would overwrite the input {file}; give another folder")
        by_name[target] = file
        jobs.append(Job(file, target))
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise PhaseRLError(f"output={output}: {existing} is a file, not a folder")
    cli.writable_folder(f"output={output}", existing)
    if existing != folder and jobs:
        jobs[0].notes.append(f"created folder {folder}")
    return jobs


def _read(cfg: EstimateConfig, path: Path) -> tuple[list, str | None]:
    """The trajectories of the markers asked for, each checked for a plausible scale; and a note
    on the other markers (one marker read)."""
    from phase_rl.data.recordings import check_scale, list_markers, read_recording

    names = list_markers(path)
    wanted = [cfg.marker] if cfg.markers is None else marker_list(cfg.markers) or names or [None]
    trajectories = [check_scale(read_recording(path, marker=name, unit=cfg.unit, rate=cfg.rate).require_data())
                    for name in wanted]
    if cfg.markers is not None:
        return trajectories, None
    others = [m for m in names if m != trajectories[0].marker]
    note = None
    if others:
        shown = ", ".join(others[:6]) + (f", ... ({len(others)})" if len(others) > 6 else "")
        what = "object" if trajectories[0].extra.get("format") == "objects" else "marker"
        note = f"{len(others)} other {what}{'s' if len(others) > 1 else ''} not read ({shown}; markers=all reads them all)"
    return trajectories, note


def _unit_note(trajectory) -> str | None:
    extra = trajectory.extra
    if extra.get("unit_from") != "default":
        return None
    return f"unit {extra.get('unit')} assumed (the file states none; unit= to change)"


def _check_length(cfg: EstimateConfig, path: Path, trajectory, estimator) -> None:
    """A recording shorter than the warm-up at the model's rate is refused, naming it."""
    rate = estimator.rate
    if cfg.calibration.samples is None:
        if abs(trajectory.rate - rate) > 1e-6:
            raise PhaseRLError(f"{path}: calibration.samples=null needs a recording at {rate:g} Hz")
        return
    at_model_rate = int((len(trajectory) - 1) / trajectory.rate * rate) + 1
    warmup = cfg.calibration.samples + estimator.config.window
    if at_model_rate < warmup:
        raise PhaseRLError(
            f"{path}{':' + trajectory.marker if trajectory.marker else ''}: recording too short: "
            f"{trajectory.duration:.2f} s, shorter than the warm-up of {warmup} samples at {rate:g} Hz "
            f"({warmup / rate:.2f} s: calibration.samples={cfg.calibration.samples} + the window)"
        )


def _phases(estimator, trajectories, calibration_samples: int | None):
    """Phases and measured flags ``[T, n]`` of a file's trajectories, on its time axis."""
    import numpy as np

    from phase_rl.serving.online import OnlinePhaseEstimator

    positions = np.stack([trajectory.positions for trajectory in trajectories], 1)
    if calibration_samples is None:
        import torch

        from phase_rl.serving.recording import estimate_recording

        phases, measured = estimate_recording(estimator, torch.from_numpy(positions).transpose(0, 1), None)
        return phases.T.double().numpy(), measured.T.numpy()
    online = OnlinePhaseEstimator(estimator, calibration_samples=calibration_samples)
    return online.estimate(positions, rate=trajectories[0].rate), online.measured


def _table(trajectories, phases, measured, several: bool) -> str:
    """The CSV text: ``t,phase,valid``, or ``t,phase_<m>,valid_<m>,...`` for several markers."""
    import numpy as np

    columns = [[f"{t:.6f}" for t in trajectories[0].times]]
    header = ["t"]
    for i, trajectory in enumerate(trajectories):
        suffix = f"_{trajectory.marker or i + 1}" if several else ""
        header += [f"phase{suffix}", f"valid{suffix}"]
        columns += [["nan" if np.isnan(p) else f"{p:.6f}" for p in phases[:, i].tolist()],
                    [str(int(m)) for m in measured[:, i].tolist()]]
    return ",".join(header) + "\n" + "\n".join(",".join(row) for row in zip(*columns)) + "\n"


def _summary(job: Job, trajectories, phases, measured, rate: float, notes: list[str]) -> str:
    import numpy as np

    trajectory = trajectories[0]
    first = np.flatnonzero(np.isfinite(phases).any(1))
    start = f"first phase at {trajectory.times[first[0]]:.2f} s" if len(first) else f"no phase ({job.path.name} too short)"
    gaps = int((np.isfinite(phases) & ~measured).sum())
    if abs(trajectory.rate - rate) > 1e-6 * rate:
        notes.append(f"resampled {trajectory.rate:g} Hz -> {rate:g} Hz for the estimator, phases mapped back")
    notes += [note for note in {_unit_note(t) for t in trajectories} if note]
    names = ",".join(t.marker for t in trajectories) if len(trajectories) > 1 else trajectory.marker
    return (
        f"{job.output}: {len(phases)} samples at {trajectory.rate:g} Hz from {job.path.name}"
        f"{':' + names if names else ''}, {start}, {gaps} samples extrapolated through gaps"
        + "".join(f"; {note}" for note in notes)
    )


def estimate_files(cfg: EstimateConfig) -> str:
    """Run the estimator on every recording ``cfg.input`` names and write their CSVs; returns the
    summary (a line per recording). Every input is read and checked before the first estimate."""
    jobs = plan(cfg)
    from tqdm import tqdm

    from phase_rl.modules.lstm import TrainedEstimator
    from phase_rl.run import atomic_write_text

    estimator = TrainedEstimator.load(cfg.checkpoint)
    read = []
    for job in jobs:
        trajectories, note = _read(cfg, job.path)
        for trajectory in trajectories:
            _check_length(cfg, job.path, trajectory, estimator)
        read.append((job, trajectories, note))
    lines = []
    for job, trajectories, note in tqdm(read, desc="estimate", unit="file", disable=len(jobs) == 1, leave=False):
        phases, measured = _phases(estimator, trajectories, cfg.calibration.samples)
        atomic_write_text(job.output, _table(trajectories, phases, measured, cfg.markers is not None))
        notes = job.notes + ([] if note is None else [note])
        lines.append(_summary(job, trajectories, phases, measured, estimator.rate, notes))
    if len(jobs) > 1:
        lines.append(f"{Path(cfg.output)}: {len(jobs)} recordings, {sum(len(t) for _, t, _ in read)} markers")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    return cli.main(COMMAND, lambda args: estimate_files(parse(args)), argv)


if __name__ == "__main__":
    sys.exit(main())
