"""A virtual agent that joins a group: the participants' phases in, the agent's motion out, live.

    python -m phase_rl.agent source=file input=FILE [markers=[P1,P2,...]] [output=agent.csv] [realtime=true]
    python -m phase_rl.agent source=lsl [lsl.name=NAME] [markers=[...]] [output=agent.csv]
    cat samples.csv | python -m phase_rl.agent source=stdin [unit=mm] [rate=100]

Every input sample: each participant's phase is estimated online (the ``OnlinePhaseEstimator``
step of ``python -m phase_rl.stream``, with its calibration buffer and gap handling); the
agent's own oscillator is integrated (its phase is known: it is virtual); every control period
the policy (``policy=dqn``: the shipped agent of ``agent=``, or ``checkpoint=PATH``; or a
baseline: ``fixed``, ``kuramoto``, ``phase_locking``) reads the sync observation of the group
with the agent and changes the agent's frequency; the agent's 3-D position is synthesised from
its phase (around ``motion.centre_m``, half peak-to-peak ``motion.amplitude_m``; null: the
group's own) for an avatar to follow.

Out, one row per input sample, with the input's timestamp: ``t, agent_phase, agent_frequency,
agent_x, agent_y, agent_z, r, r_without_agent, measured`` (radians, rad/s, metres; ``r`` the
order parameter of the present participants and the agent, ``measured`` the participants
measured rather than extrapolated), as CSV (``output=PATH``; stdout for ``source=file|stdin``)
and, for ``source=lsl`` (or ``lsl.outlet=true``), an LSL outlet ``<input name>_agent`` of type
``Agent`` with the eight columns after ``t`` as channels, each sample stamped with its input's
timestamp. Until every participant has a phase, and while fewer than ``min_participants`` are
present (a participant extrapolated for longer than ``lost_after_s`` leaves r and the
observation), the agent moves at ``default_frequency`` and takes no decision; stderr says so as
it happens. Input above the estimator's rate is resampled online. The summary goes to stderr;
docs/agent.md has the details (what the agent was trained for, what changes with M).
"""

from __future__ import annotations

import math
import os
import socket
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from phase_rl import cli
from phase_rl.cli import option
from phase_rl.errors import PhaseRLError
from phase_rl.serving import BACKENDS

SOURCES = ("file", "lsl", "stdin")
POLICIES = ("dqn", "fixed", "kuramoto", "phase_locking")  # phase_rl.evaluation.agent_loop.POLICIES (checked there too)
CHUNK = 256  # LSL samples pulled at most at once
LINGER_S = 0.25  # the outlet stays this long after the last sample, for its consumers


@dataclass
class CalibrationOptions:
    samples: int = option(200, "buffer of the first samples each participant's calibration is fitted on")


@dataclass
class MotionOptions:
    amplitude_m: float | None = option(0.1, "half peak-to-peak of the agent's motion (m); null: the group's mean")
    centre_m: list[float] = option((0.0, 0.0, 0.0), "centre of the agent's motion [x,y,z] (m)")  # noqa: RUF009


@dataclass
class PhaseLockingOptions:
    gain: float = option(2.0, "policy=phase_locking: K, rad/s per rad of lead")
    tau_s: float = option(0.5, "policy=phase_locking: time constant of the group frequency estimate (s)")


@dataclass
class AgentLslOptions:
    name: str | None = option(None, "input stream name")
    type: str | None = option("Mocap", "input stream type (compared case-insensitively); null: any")
    source_id: str | None = option(None, "input stream source_id")
    timeout_s: float = option(10.0, "how long to look for the stream (and for its metadata)")
    outlet: bool | None = option(None, "publish the agent's LSL outlet; null: for source=lsl only")
    output: str | None = option(None, "outlet name; null: <input name>_agent")
    clock_sync: bool | None = option(None, "map timestamps to this host's clock; null: only if the input is on another host")


@dataclass
class AgentConfig:
    source: str = option("???", "file, lsl or stdin")
    input: str | None = option(None, "source=file: the group recording (Vicon Nexus / Objects CSV, C3D), one marker per participant")
    markers: list[str] | None = option(None, "the participants' markers; null: every marker")  # noqa: RUF009
    output: str | None = option(None, "CSV of the rows; '-': stdout; null: stdout for source=file|stdin, none for lsl")
    policy: str = option("dqn", "dqn, fixed, kuramoto or phase_locking")
    agent: str = option("group1", "policy=dqn: the shipped agent (group1 or group2; trained with 7 oscillators)")
    checkpoint: str | None = option(None, "a DQN checkpoint instead of the shipped agent (its env sets dt, decisions, actions)")
    estimator: str | None = option(None, "estimator checkpoint; null: the one shipped with phase_rl")
    default_frequency: float | None = option(None, "rad/s before the group is seen and when it is lost; null: the trained env's")
    lost_after_s: float = option(1.0, "a participant extrapolated through a gap for longer leaves r and the observation")
    min_participants: int = option(2, "fewer present participants: the group is lost")
    calibration: CalibrationOptions = field(default_factory=CalibrationOptions)
    motion: MotionOptions = field(default_factory=MotionOptions)
    phase_locking: PhaseLockingOptions = field(default_factory=PhaseLockingOptions)
    unit: str | None = option(None, "mm, cm or m of positions that state none (stdin: m by default)")
    rate: float | None = option(None, "rate (Hz) of an input that states none (LSL irregular, stdin, x,y,z files)")
    realtime: bool = option(False, "source=file: pace the replay at the recording's rate")
    zeros_are_gaps: bool = option(True, "lsl/stdin: a position of exactly (0, 0, 0) is an occluded marker")
    max_samples: int | None = option(None, "stop after this many input samples")
    duration_s: float | None = option(None, "stop after this many seconds")
    header: bool = option(True, "CSV: write the header line first")
    threads: int = option(1, "torch threads")
    backend: str = option("auto", "the estimator's backend: auto (compile where a C++ compiler is present, else torch), torch, compile or onnxruntime (docs/export.md)")
    lsl: AgentLslOptions = field(default_factory=AgentLslOptions)


COMMAND = cli.Command(
    "agent",
    __doc__,
    AgentConfig,
    examples=(
        "python -m phase_rl.agent source=file input=tests/data/coupled_group_7.csv output=agent.csv",
        "python -m phase_rl.agent source=file input=tests/data/coupled_group_7.csv policy=phase_locking output=-",
        "python -m phase_rl.agent source=lsl lsl.name=Vicon markers=[P1,P2,P3] backend=compile",
    ),
)


def parse(argv: list[str]) -> AgentConfig:
    """The options, checked before torch (and pylsl) load: values, files, extras."""
    cfg = cli.parse(COMMAND, argv)
    if cfg.source not in SOURCES:
        raise PhaseRLError(f"source={cfg.source}: must be one of {', '.join(SOURCES)}")
    if cfg.policy not in POLICIES:
        raise PhaseRLError(f"policy={cfg.policy}: not one of {', '.join(POLICIES)}")
    if cfg.backend not in BACKENDS:
        raise PhaseRLError(f"backend={cfg.backend}: not one of {', '.join(BACKENDS)}")
    for key, value in (("max_samples", cfg.max_samples), ("duration_s", cfg.duration_s), ("rate", cfg.rate),
                       ("default_frequency", cfg.default_frequency), ("lost_after_s", cfg.lost_after_s),
                       ("motion.amplitude_m", cfg.motion.amplitude_m), ("phase_locking.tau_s", cfg.phase_locking.tau_s)):
        if value is not None and not value > 0:
            raise PhaseRLError(f"{key}={value}: must be positive")
    if cfg.calibration.samples < 2:
        raise PhaseRLError(f"calibration.samples={cfg.calibration.samples}: must be >= 2")
    if cfg.min_participants < 1:
        raise PhaseRLError(f"min_participants={cfg.min_participants}: must be >= 1")
    if len(cfg.motion.centre_m) != 3:
        raise PhaseRLError(f"motion.centre_m={list(cfg.motion.centre_m)}: must be [x,y,z]")
    if cfg.markers is not None and len(set(cfg.markers)) != len(cfg.markers):
        raise PhaseRLError(f"markers={cfg.markers}: a marker is named twice")
    _check_files(cfg)
    if cfg.source == "lsl" or cfg.lsl.outlet:
        cli.require(["pylsl"], "source=lsl" if cfg.source == "lsl" else "lsl.outlet=true", "stream")
    if cfg.backend == "onnxruntime":
        cli.require(["onnxruntime"], "backend=onnxruntime", "export")
    return cfg


def _check_files(cfg: AgentConfig) -> None:
    if cfg.source == "file":
        if cfg.input is None:
            raise PhaseRLError("source=file needs input=FILE (a recording with one marker per participant)")
        path = cli.check_input("input", cfg.input)
        if path.suffix.lower() == ".c3d":
            cli.require(["ezc3d"], "reading a .c3d file", "c3d")
    elif cfg.input is not None:
        raise PhaseRLError(f"input={cfg.input}: only for source=file (source={cfg.source})")
    if cfg.output not in (None, "-"):
        cli.check_output("output", cfg.output, inputs=[Path(cfg.input)] if cfg.input else [])
    cli.check_checkpoint("checkpoint", cfg.checkpoint)
    cli.check_checkpoint("estimator", cfg.estimator)


# --------------------------------------------------------------------------- outputs


def _cell(value: float) -> str:
    return "nan" if math.isnan(value) else f"{value:.6f}"


class Outputs:
    """Where the rows go: a CSV (a file, written to a temporary name and renamed when the run
    ends, or stdout) and/or an LSL outlet."""

    def __init__(self, cfg: AgentConfig, columns: tuple[str, ...]):
        self.handle: TextIO | None = None
        self.temporary: str | None = None
        self.outlet = None
        self.path = None if cfg.output in (None, "-") else Path(cfg.output).expanduser()
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, self.temporary = tempfile.mkstemp(dir=self.path.parent, prefix=f".{self.path.name}.", suffix=".tmp")
            self.handle = os.fdopen(fd, "w")
        elif cfg.output == "-" or cfg.source != "lsl":
            self.handle = sys.stdout
        if self.handle is not None and cfg.header:
            self.handle.write(",".join(columns) + "\n")

    def open_outlet(self, pylsl, name: str, rate: float, source: str, columns: tuple[str, ...]) -> None:
        info = pylsl.StreamInfo(name, "Agent", len(columns) - 1, rate, pylsl.cf_double64, f"{source}_agent")
        channels = info.desc().append_child("channels")
        units = {"agent_phase": "radians", "agent_frequency": "rad/s", "agent_x": "meters", "agent_y": "meters", "agent_z": "meters"}
        for column in columns[1:]:
            channel = channels.append_child("channel")
            channel.append_child_value("label", column)
            channel.append_child_value("unit", units.get(column, ""))
        self.outlet = pylsl.StreamOutlet(info)
        self.info = info

    def write(self, row, t_text: str | None = None, stamp: float | None = None) -> None:
        if self.handle is not None:
            cells = [t_text if t_text is not None else f"{row[0]:.6f}"] + [_cell(v) for v in row[1:-1]] + [str(int(row[-1]))]
            self.handle.write(",".join(cells) + "\n")
            if self.path is None:
                self.handle.flush()
        if self.outlet is not None:
            self.outlet.push_sample(row[1:].tolist(), stamp if stamp is not None else 0.0)

    def close(self, keep: bool) -> str | None:
        """Close the CSV (renamed into place if ``keep``, removed otherwise); the outlet lingers."""
        if self.outlet is not None:
            if keep and self.outlet.have_consumers():
                time.sleep(LINGER_S)
            self.outlet = None
        if self.path is None or self.handle is None:
            return None
        self.handle.close()
        if keep:
            os.replace(self.temporary, self.path)
            return f"wrote {self.path}"
        Path(self.temporary).unlink(missing_ok=True)
        return None


# --------------------------------------------------------------------------- the run


@dataclass
class Session:
    """One run's loop and its statistics for the summary."""

    cfg: AgentConfig
    loop: object
    outputs: Outputs
    source: str
    started: float = field(default_factory=time.perf_counter)
    rows: int = 0
    r_sum: float = 0.0
    r_count: int = 0
    default_samples: int = 0
    latencies: list = field(default_factory=list)

    def step(self, position, t: float, arrived: float, t_text: str | None = None, stamp: float | None = None) -> None:
        row = self.loop.step(position, t)
        self.outputs.write(row, t_text, stamp)
        if self.loop.stream.first_phase is not None:
            self.latencies.append(time.perf_counter() - arrived)
        self.rows += 1
        self.default_samples += int(self.loop.last.default)
        if not math.isnan(row[6]):
            self.r_sum, self.r_count = self.r_sum + row[6], self.r_count + 1

    def stop_reason(self) -> str | None:
        if self.cfg.max_samples is not None and self.rows >= self.cfg.max_samples:
            return f"max_samples={self.cfg.max_samples} reached"
        if self.cfg.duration_s is not None and time.perf_counter() - self.started >= self.cfg.duration_s:
            return f"duration_s={self.cfg.duration_s:g} reached"
        return None

    def summary(self, reason: str) -> str:
        import numpy as np

        controller, stream = self.loop.controller, self.loop.stream
        names = ", ".join(m or "(unnamed)" for m in stream.layout.markers)
        elapsed = time.perf_counter() - self.started
        parts = [f"agent: {self.rows} samples x {stream.n} participants ({names}) {self.source} in {elapsed:.1f} s",
                 f"policy {self.cfg.policy}" + (f" ({controller.trained.path.name})" if self.cfg.policy == "dqn" else ""),
                 f"trained with M = {controller.trained.trained_size}, here M = {stream.n + 1}"]
        if self.loop.resampler.passthrough is False:
            parts.append(f"input resampled {self.loop.resampler.rate_in:g} -> {self.loop.resampler.rate:g} Hz")
        parts.append(f"first estimate at sample {stream.first_phase}" if stream.first_phase is not None else "no estimate yet (warm-up)")
        parts.append(f"<r> with agent {self.r_sum / self.r_count:.4f}" if self.r_count else "no r yet")
        parts.append(f"{controller.decisions} decisions; {self.default_samples} samples at the default frequency "
                     f"{controller.default_frequency:g} rad/s")
        if self.latencies:
            median, p99 = np.percentile(np.asarray(self.latencies), [50, 99]) * 1e3
            parts.append(f"added latency median {median:.3f} ms, p99 {p99:.3f} ms (after warm-up)")
        parts.append(f"stopped: {reason}")
        return "; ".join(parts)


def _warn(t: float, message: str) -> None:
    print(f"agent: t={t:.3f} s: {message}", file=sys.stderr, flush=True)


def _session(cfg: AgentConfig, layout, rate_in: float, source: str, outputs: Outputs) -> Session:
    """The estimator, the trained agent and the loop for ``layout``'s participants at ``rate_in``."""
    import torch

    from phase_rl.evaluation.agent_loop import AgentLoop, AgentSettings, TrainedAgent
    from phase_rl.serving.inputs import PhaseStream
    from phase_rl.serving.online import OnlinePhaseEstimator

    if len(layout.markers) < 2:
        raise PhaseRLError(f"{source}: {len(layout.markers)} participant ({', '.join(layout.markers)}); the agent needs a group of >= 2")
    torch.set_num_threads(max(1, cfg.threads))
    trained = TrainedAgent.load(cfg.checkpoint, cfg.agent)
    online = OnlinePhaseEstimator.from_checkpoint(cfg.estimator, calibration_samples=cfg.calibration.samples, backend=cfg.backend)
    settings = AgentSettings(
        policy=cfg.policy, default_frequency=cfg.default_frequency, lost_after_s=cfg.lost_after_s,
        min_participants=cfg.min_participants, phase_locking_gain=cfg.phase_locking.gain,
        phase_locking_tau_s=cfg.phase_locking.tau_s, amplitude_m=cfg.motion.amplitude_m,
        centre_m=tuple(float(c) for c in cfg.motion.centre_m),
    )  # fmt: skip
    loop = AgentLoop(PhaseStream(online, layout, cfg.zeros_are_gaps), trained, settings, rate_in, warn=_warn)
    if not loop.resampler.passthrough:
        print(f"agent: input at {rate_in:g} Hz resampled online to the estimator's {online.rate:g} Hz", file=sys.stderr)
    return Session(cfg, loop, outputs, source)


def _file_source(cfg: AgentConfig):
    """The recording's participants: a layout naming them, positions ``[T, n, 3]`` (m) and the rate."""
    import numpy as np

    from phase_rl.data.recordings import (
        check_scale,
        list_markers,
        marker_keys,
        read_recording,
        select,
    )
    from phase_rl.serving.inputs import Layout

    names = list_markers(cfg.input)
    if not names:
        raise PhaseRLError(f"input={cfg.input}: holds one unnamed trajectory; the agent needs a recording with one marker per participant")
    if cfg.markers is not None:
        names = [names[select(cfg.input, names, m, marker_keys)] for m in cfg.markers]
    trajectories = [check_scale(read_recording(cfg.input, marker=m, unit=cfg.unit, rate=cfg.rate)) for m in names]
    rate = trajectories[0].rate
    n = len(names)
    layout = Layout(tuple(names), np.zeros((n, 3), dtype=np.intp), np.ones((n, 3)))
    return layout, np.stack([t.positions for t in trajectories], 1), rate


def run_file(cfg: AgentConfig, outputs: Outputs) -> tuple[Session, str]:
    layout, positions, rate = _file_source(cfg)
    session = _session(cfg, layout, rate, f"from {cfg.input}", outputs)
    if cfg.lsl.outlet:
        from phase_rl.serving.inputs import load_pylsl

        pylsl = load_pylsl()
        session.outputs.open_outlet(pylsl, cfg.lsl.output or "phase_rl_agent", rate, "phase_rl", session_columns())
    session.started = start = time.perf_counter()
    for k, position in enumerate(positions):
        if cfg.realtime:
            delay = start + k / rate - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        session.step(position, k / rate, time.perf_counter())
        reason = session.stop_reason()
        if reason:
            return session, reason
    return session, "end of recording"


def session_columns() -> tuple[str, ...]:
    from phase_rl.evaluation.agent_loop import COLUMNS

    return COLUMNS


def _stdin_lines(stdin: TextIO) -> Iterator[tuple[int, list[str] | None, list[str]]]:
    """``(line number, header labels or None, cells)`` of the data lines of ``stdin``."""
    from phase_rl.serving.inputs import is_number

    labels = None
    for number, raw in enumerate(iter(stdin.readline, ""), 1):
        text = raw.strip()
        if not text or text.startswith("#"):
            continue
        cells = [c.strip() for c in text.split(",")]
        if labels is None and not is_number(cells[0]):
            labels = cells[1:]
            continue
        yield number, labels, cells


def run_stdin(cfg: AgentConfig, stdin: TextIO, outputs: Outputs) -> tuple[Session, str]:
    """``t,x1,y1,z1,x2,...`` lines (an optional header naming the markers) at the estimator's rate
    (or ``rate=``, checked against the steps of t)."""
    import numpy as np

    from phase_rl.serving.inputs import channel_layout, check_rate, float_cell

    session, ncols, times = None, 0, []
    for number, labels, cells in _stdin_lines(stdin):
        arrived = time.perf_counter()
        if session is None:
            if len(cells) < 7 or (len(cells) - 1) % 3:
                raise PhaseRLError(f"stdin line {number}: {len(cells)} fields; expected t and 3 per participant (>= 2)")
            layout = channel_layout("stdin", len(cells) - 1, labels, None, cfg.markers, cfg.unit or "m")
            ncols = len(cells)
            session = _session(cfg, layout, cfg.rate or _model_rate(cfg), "from stdin", outputs)
        elif len(cells) != ncols:
            raise PhaseRLError(f"stdin line {number}: {len(cells)} fields, expected {ncols} as on the first data line")
        t = float_cell(number, 0, cells[0])
        if math.isnan(t):
            raise PhaseRLError(f"stdin line {number}: column 1: t is missing")
        if cfg.rate is None and len(times) < 11:
            times.append(t)
            if len(times) == 11:
                step = float(np.median(np.diff(times)))
                check_rate(f"stdin: t steps by {step:g} s (median of lines up to {number}), i.e.", 1.0 / step, session.loop.resampler.rate)
        values = np.array([float_cell(number, c, cells[c]) for c in range(1, ncols)])
        session.step(session.loop.stream.positions(values), t, arrived, t_text=cells[0])
        reason = session.stop_reason()
        if reason:
            return session, reason
    if session is None:
        raise PhaseRLError("stdin: no data lines; expected t,x1,y1,z1,x2,y2,z2,... lines")
    return session, "end of input"


def _model_rate(cfg: AgentConfig) -> float:
    from phase_rl.modules.lstm import TrainedEstimator

    return TrainedEstimator.load(cfg.estimator).rate


def _open_lsl(cfg: AgentConfig, pylsl):
    """The input's inlet (opened), its info and the channel layout."""
    from phase_rl.serving.inputs import channel_layout, channel_metadata, resolve_input

    found = resolve_input(pylsl, cfg.lsl)
    where = f"LSL stream {found.name()!r}"
    if found.channel_format() == pylsl.cf_string:
        raise PhaseRLError(f"{where}: has string channels, not positions")
    clock_sync = cfg.lsl.clock_sync if cfg.lsl.clock_sync is not None else found.hostname() != socket.gethostname()
    inlet = pylsl.StreamInlet(found, max_buflen=360, recover=False, processing_flags=pylsl.proc_clocksync if clock_sync else 0)
    timeout = max(cfg.lsl.timeout_s, 1.0)
    try:
        info = inlet.info(timeout=timeout)
        inlet.open_stream(timeout=timeout)
    except (pylsl.util.TimeoutError, pylsl.util.LostError):
        raise PhaseRLError(f"{where}: its metadata did not arrive, or it could not be opened, within {timeout:g} s") from None
    labels, units, markers, types = channel_metadata(info)
    layout = channel_layout(where, info.channel_count(), labels, units, cfg.markers, cfg.unit, markers, types)
    rate = info.nominal_srate()
    if rate <= 0:
        if cfg.rate is None:
            raise PhaseRLError(f"{where}: has an irregular rate (nominal_srate 0); pass rate= (Hz)")
        rate = cfg.rate
    return inlet, info, layout, rate, where


def run_lsl(cfg: AgentConfig, outputs: Outputs, ready=None) -> tuple[Session, str]:
    """The agent on an LSL stream's markers; ``ready(outlet_info)`` once the outlet exists (tests)."""
    import numpy as np

    from phase_rl.serving.inputs import load_pylsl

    pylsl = load_pylsl()
    inlet, info, layout, rate, where = _open_lsl(cfg, pylsl)
    session = _session(cfg, layout, rate, f"from {where}", outputs)
    try:
        if cfg.lsl.outlet is not False:
            session.outputs.open_outlet(pylsl, cfg.lsl.output or f"{info.name()}_agent", rate,
                                        info.source_id() or info.name(), session_columns())
        if ready is not None:
            ready(getattr(session.outputs, "info", None))
        buffer = np.empty((CHUNK, info.channel_count()), dtype=np.float64)
        session.started = time.perf_counter()
        while True:
            wanted = CHUNK if cfg.max_samples is None else min(CHUNK, cfg.max_samples - session.rows)
            try:
                values, stamps = inlet.pull_chunk(timeout=0.1, max_samples=wanted, dest_obj=buffer, min_samples=1, as_numpy=True)
            except pylsl.util.LostError:
                return session, "input stream lost"
            arrived = time.perf_counter()
            positions = session.loop.stream.positions(values[: len(stamps)])
            for position, stamp in zip(positions, stamps):
                session.step(position, float(stamp), arrived, stamp=float(stamp))
            reason = session.stop_reason()
            if reason:
                return session, reason
    finally:
        inlet.close_stream()


def run(cfg: AgentConfig, stdin: TextIO | None = None, ready=None) -> str:
    """Run the agent; returns the summary line. The CSV is kept on a stop (end, limit, Ctrl-C),
    removed on an error (nothing half-written)."""
    outputs = Outputs(cfg, session_columns())
    session, reason, failed = None, "interrupted", True
    try:
        if cfg.source == "file":
            session, reason = run_file(cfg, outputs)
        elif cfg.source == "stdin":
            session, reason = run_stdin(cfg, stdin or sys.stdin, outputs)
        else:
            session, reason = run_lsl(cfg, outputs, ready=ready)
        failed = False
    except (KeyboardInterrupt, cli.Stopped):
        failed = False
    finally:
        note = outputs.close(keep=not failed and session is not None)
    if session is None:
        return "agent: no samples; stopped: interrupted before the first sample"
    return session.summary(reason) + (f"; {note}" if note else "")


def main(argv: list[str] | None = None) -> int:
    """:func:`phase_rl.cli.main_until_stopped`: the summary on stderr (stdout may be data), SIGTERM as Ctrl-C."""
    return cli.main_until_stopped(COMMAND, lambda args: run(parse(args)), argv)


if __name__ == "__main__":
    sys.exit(main())
