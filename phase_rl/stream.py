"""Live phase estimation: positions in, phases out, one sample at a time.

    python -m phase_rl.stream source=lsl [lsl.name=NAME] [lsl.type=Mocap] [markers=[HAN1,WRI]]
                              [unit=mm] [checkpoint=PATH] [calibration.samples=200]
                              [max_samples=N] [duration_s=S]
    cat samples.csv | python -m phase_rl.stream source=stdin [unit=mm] [markers=[...]]

``source=lsl`` resolves a Lab Streaming Layer stream (by ``lsl.name`` / ``lsl.type`` /
``lsl.source_id``), picks the markers from the channel labels of its metadata
(``HAN1_X``, ``HAN1:X``, ``HAN1 X``, ... or the XDF MoCap ``<marker>`` / ``<type>PositionX``
tags; without usable labels every consecutive triple of channels is a marker named 1, 2, ...),
and publishes an outlet ``<input name>_phase`` of type ``Phase``, one float32 channel per
marker (radians, NaN during warm-up), at the input rate, each sample with the timestamp
of the input sample it was computed from. It runs until the input stream is lost, a
``max_samples`` / ``duration_s`` limit is reached, or Ctrl-C / SIGTERM.

``source=stdin`` reads ``t,x,y,z`` lines (or ``t,x1,y1,z1,x2,...`` for several markers,
counted on the first data line; an optional header line; an empty field or ``nan`` is an
occluded sample) and writes ``t,phase,valid`` lines (``t,phase_<m>,valid_<m>,...`` for
several markers) to stdout, flushed per line. A malformed line stops the run with
``error: stdin line N: ...`` (exit status 2); the lines before it have been written.

Both sources run the same :class:`PhaseStream`, a thin wrapper over
:meth:`OnlinePhaseEstimator.step`: the phases equal ``python -m phase_rl.estimate`` on the
same recording. The one-line summary (samples, markers, added latency, why it stopped)
goes to stderr, so that stdout carries only data. docs/streaming.md has the details.
"""

from __future__ import annotations

import math
import os
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np

from phase_rl import cli
from phase_rl.cli import option
from phase_rl.errors import PhaseRLError
from phase_rl.serving import BACKENDS
from phase_rl.serving.inputs import (
    Layout,
    PhaseStream,
    channel_layout,
    channel_metadata,
    check_rate,
    float_cell,
    format_value,
    is_number,
    load_pylsl,
    resolve_input,
)

#: Samples pulled from the inlet at most at once.
CHUNK = 256
#: Seconds the outlet stays after the last sample, for its consumers to receive it.
LINGER_S = 0.25


# --------------------------------------------------------------------------- config


@dataclass
class CalibrationOptions:
    samples: int | None = option(200, "buffer of the first samples the calibration is fitted on (a stream has no whole recording)")


@dataclass
class LslOptions:
    name: str | None = option(None, "input stream name")
    type: str | None = option("Mocap", "input stream type (compared case-insensitively); null: any")
    source_id: str | None = option(None, "input stream source_id, to tell same-named streams apart")
    timeout_s: float = option(10.0, "how long to look for the stream (and for its metadata)")
    output: str | None = option(None, "outlet name; null: <input name>_phase")
    output_type: str = option("Phase", "outlet type")
    valid_channels: bool = option(False, "add one 0/1 channel per marker: measured (1) or extrapolated (0)")
    clock_sync: bool | None = option(None, "map timestamps to this host's clock; null: only if the input is on another host")


@dataclass
class StreamConfig:
    source: str = option("???", "lsl or stdin")
    markers: list[str] | None = option(None, "markers by label (LSL metadata, stdin header); null: every marker")  # noqa: RUF009
    unit: str | None = option(None, "mm, cm or m of positions without unit metadata (stdin: m by default)")
    rate: float | None = option(None, "rate (Hz) of a stream that does not state one (LSL irregular, stdin)")
    checkpoint: str | None = option(None, "estimator checkpoint; null: the one shipped with phase_rl")
    calibration: CalibrationOptions = field(default_factory=CalibrationOptions)
    zeros_are_gaps: bool = option(True, "a position of exactly (0, 0, 0) is an occluded marker")
    max_samples: int | None = option(None, "stop after this many input samples")
    duration_s: float | None = option(None, "stop after this many seconds")
    header: bool = option(True, "stdin: write a header line first")
    threads: int = option(1, "torch threads (one is fastest for one sample at a time)")
    backend: str = option("auto", "auto (compile where a C++ compiler is present, else torch), torch, compile or onnxruntime: the same step, compiled or exported (docs/export.md)")
    lsl: LslOptions = field(default_factory=LslOptions)



COMMAND = cli.Command(
    "stream",
    __doc__,
    StreamConfig,
    examples=(
        "python -m phase_rl.stream source=lsl lsl.type=Mocap markers=[HAN1,WRI]",
        "cat samples.csv | python -m phase_rl.stream source=stdin unit=mm",
        "python -m phase_rl.stream source=lsl lsl.name=Vicon backend=onnxruntime duration_s=600",
    ),
)


def parse(argv: list[str]) -> StreamConfig:
    """The options, checked before torch (and pylsl) load: values, the checkpoint, the extras."""
    cfg = cli.parse(COMMAND, argv)
    if cfg.source not in ("lsl", "stdin"):
        raise PhaseRLError(f"source={cfg.source}: must be lsl or stdin")
    if cfg.calibration.samples is None:
        raise PhaseRLError(
            "calibration.samples=null calibrates on a whole recording, which a stream does not have; give a number of samples"
        )
    if cfg.calibration.samples < 2:
        raise PhaseRLError(f"calibration.samples={cfg.calibration.samples}: must be >= 2")
    for key in ("max_samples", "duration_s", "rate"):
        value = getattr(cfg, key)
        if value is not None and not value > 0:
            raise PhaseRLError(f"{key}={value}: must be positive")
    if cfg.lsl.timeout_s < 0:
        raise PhaseRLError(f"lsl.timeout_s={cfg.lsl.timeout_s}: must be >= 0")
    if cfg.markers is not None and len(set(cfg.markers)) != len(cfg.markers):
        raise PhaseRLError(f"markers={cfg.markers}: a marker is named twice")
    if cfg.backend not in BACKENDS:
        raise PhaseRLError(f"backend={cfg.backend}: not one of {', '.join(BACKENDS)}")
    cli.check_checkpoint("checkpoint", cfg.checkpoint)
    if cfg.source == "lsl":
        cli.require(["pylsl"], "source=lsl", "stream")
    if cfg.backend == "onnxruntime":
        cli.require(["onnxruntime"], "backend=onnxruntime", "export")
    return cfg


def _load(cfg: StreamConfig):
    import torch

    from phase_rl.serving.online import OnlinePhaseEstimator

    torch.set_num_threads(max(1, cfg.threads))
    return OnlinePhaseEstimator.from_checkpoint(
        cfg.checkpoint, calibration_samples=cfg.calibration.samples, backend=cfg.backend
    )


def _limits_reached(cfg: StreamConfig, stream: PhaseStream, started: float) -> str | None:
    if cfg.max_samples is not None and stream.samples >= cfg.max_samples:
        return f"max_samples={cfg.max_samples} reached"
    if cfg.duration_s is not None and time.perf_counter() - started >= cfg.duration_s:
        return f"duration_s={cfg.duration_s:g} reached"
    return None


# --------------------------------------------------------------------------- stdin


def run_stdin(cfg: StreamConfig, stdin: TextIO, stdout: TextIO) -> str:
    """Read ``t,x,y,z[,x2,y2,z2...]`` lines from ``stdin``, write ``t,phase,valid`` lines."""
    online = _load(cfg)
    if cfg.rate is not None:
        check_rate("rate=", cfg.rate, online.rate)
    stream: PhaseStream | None = None
    labels: list[str] | None = None
    ncols = 0
    times: list[float] = []
    started = time.perf_counter()
    reason = "end of input"
    number = 0
    try:
        for number, raw in enumerate(iter(stdin.readline, ""), 1):
            arrived = time.perf_counter()
            text = raw.strip()
            if not text or text.startswith("#"):
                continue
            cells = [c.strip() for c in text.split(",")]
            if stream is None:
                if labels is None and not is_number(cells[0]):
                    labels = cells[1:]  # the header: its labels name the markers
                    continue
                if len(cells) < 4 or (len(cells) - 1) % 3:
                    raise PhaseRLError(f"stdin line {number}: {len(cells)} fields; expected t,x,y,z (or t and 3 per marker)")
                if labels is not None and len(labels) != len(cells) - 1:
                    raise PhaseRLError(f"stdin line {number}: {len(cells)} fields, but the header has {len(labels) + 1}")
                ncols = len(cells)
            elif len(cells) != ncols:
                raise PhaseRLError(f"stdin line {number}: {len(cells)} fields, expected {ncols} as on the first data line")
            t = float_cell(number, 0, cells[0])
            if math.isnan(t):
                raise PhaseRLError(f"stdin line {number}: column 1: t is missing")
            values = np.array([float_cell(number, c, cells[c]) for c in range(1, ncols)])
            if stream is None:
                layout = channel_layout("stdin", ncols - 1, labels, None, cfg.markers, cfg.unit or "m")
                stream = PhaseStream(online, layout, cfg.zeros_are_gaps)
                if cfg.header:
                    names = layout.markers
                    columns = ["phase,valid"] if len(names) == 1 else [f"phase_{m},valid_{m}" for m in names]
                    stdout.write("t," + ",".join(columns) + "\n")
            elif t <= stream.last_time:
                raise PhaseRLError(f"stdin line {number}: t {cells[0]} is not after the previous t {stream.last_time:g}")
            if cfg.rate is None and len(times) < 11:
                times.append(t)
                if len(times) == 11:
                    step = float(np.median(np.diff(times)))
                    check_rate(f"stdin: t steps by {step:g} s (median of lines up to {number}), i.e.", 1.0 / step, online.rate)
            phase, measured = stream.step(stream.positions(values), t)
            stdout.write(cells[0] + "," + ",".join(f"{format_value(p)},{int(m)}" for p, m in zip(phase.tolist(), measured)) + "\n")
            stdout.flush()
            stream.record_latency(time.perf_counter() - arrived)
            stop = _limits_reached(cfg, stream, started)
            if stop:
                reason = stop
                break
    except BrokenPipeError:
        reason = "stdout closed"
        try:  # keep Python's final flush of the closed pipe quiet
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, stdout.fileno())
        except (OSError, ValueError):
            pass
    except (KeyboardInterrupt, cli.Stopped):
        reason = "interrupted"
    if stream is None:
        if reason != "end of input":
            return f"stream: no samples from stdin; stopped: {reason}"
        raise PhaseRLError(f"stdin: no data lines ({number} lines read); expected t,x,y,z lines")
    return stream.summary("from stdin", reason)


# --------------------------------------------------------------------------- LSL


def _output_info(pylsl, cfg: StreamConfig, info, layout: Layout, rate: float, online):
    name = cfg.lsl.output or f"{info.name()}_phase"
    markers = list(layout.markers)
    count = len(markers) * (2 if cfg.lsl.valid_channels else 1)
    source_id = f"{info.source_id() or info.name()}_phase"
    out = pylsl.StreamInfo(name, cfg.lsl.output_type, count, rate, pylsl.cf_float32, source_id)
    channels = out.desc().append_child("channels")
    for marker in markers:
        channel = channels.append_child("channel")
        channel.append_child_value("label", marker)
        channel.append_child_value("marker", marker)
        channel.append_child_value("type", "Phase")
        channel.append_child_value("unit", "radians")
    if cfg.lsl.valid_channels:
        for marker in markers:
            channel = channels.append_child("channel")
            channel.append_child_value("label", f"{marker}_valid")
            channel.append_child_value("marker", marker)
            channel.append_child_value("type", "Valid")
    source = out.desc().append_child("source")
    source.append_child_value("name", info.name())
    source.append_child_value("source_id", info.source_id())
    source.append_child_value("uid", info.uid())
    source.append_child_value("hostname", info.hostname())
    estimator = out.desc().append_child("phase_rl")
    estimator.append_child_value("checkpoint", cfg.checkpoint or "shipped")
    estimator.append_child_value("calibration_samples", str(online.calibration_samples))
    estimator.append_child_value("warmup_samples", str(online.warmup))
    return out


def run_lsl(cfg: StreamConfig, ready=None) -> str:
    """Estimate the phases of an LSL stream's markers and publish them; returns the summary.

    ``ready(outlet_info)`` is called once the outlet exists and the input is open (tests).
    """
    pylsl = load_pylsl()
    online = _load(cfg)
    found = resolve_input(pylsl, cfg.lsl)
    where = f"LSL stream {found.name()!r}"
    if found.channel_format() == pylsl.cf_string:
        raise PhaseRLError(f"{where}: has string channels, not positions")
    clock_sync = cfg.lsl.clock_sync
    if clock_sync is None:
        clock_sync = found.hostname() != socket.gethostname()
    inlet = pylsl.StreamInlet(
        found, max_buflen=360, recover=False, processing_flags=pylsl.proc_clocksync if clock_sync else 0
    )
    try:
        info = inlet.info(timeout=max(cfg.lsl.timeout_s, 1.0))
    except pylsl.util.TimeoutError:
        raise PhaseRLError(f"{where}: its metadata did not arrive within {max(cfg.lsl.timeout_s, 1.0):g} s") from None
    except pylsl.util.LostError:
        raise PhaseRLError(f"{where}: lost before its metadata arrived") from None
    labels, units, markers, types = channel_metadata(info)
    layout = channel_layout(where, info.channel_count(), labels, units, cfg.markers, cfg.unit, markers, types)
    rate = info.nominal_srate()
    if rate <= 0:
        if cfg.rate is None:
            raise PhaseRLError(f"{where}: has an irregular rate (nominal_srate 0); pass rate={online.rate:g} if it samples at {online.rate:g} Hz")
        rate = cfg.rate
    check_rate(f"{where}: samples at", rate, online.rate)
    stream = PhaseStream(online, layout, cfg.zeros_are_gaps)
    out_info = _output_info(pylsl, cfg, info, layout, rate, online)
    outlet = pylsl.StreamOutlet(out_info)
    try:
        inlet.open_stream(timeout=max(cfg.lsl.timeout_s, 1.0))
    except (pylsl.util.TimeoutError, pylsl.util.LostError):
        raise PhaseRLError(f"{where}: could not be opened within {max(cfg.lsl.timeout_s, 1.0):g} s") from None
    if ready is not None:
        ready(out_info)
    buffer = np.empty((CHUNK, info.channel_count()), dtype=inlet.np_dtype if hasattr(inlet, "np_dtype") else np.float64)
    width = stream.n * (2 if cfg.lsl.valid_channels else 1)
    sample = np.empty((1, width), dtype=np.float32)
    started = stream.started = time.perf_counter()
    reason = None
    try:
        while reason is None:
            wanted = CHUNK if cfg.max_samples is None else min(CHUNK, cfg.max_samples - stream.samples)
            try:
                values, stamps = inlet.pull_chunk(timeout=0.1, max_samples=wanted, dest_obj=buffer, min_samples=1, as_numpy=True)
            except pylsl.util.LostError:
                reason = "input stream lost"
                break
            arrived = time.perf_counter()
            count = len(stamps)
            if count:
                stream.max_chunk = max(stream.max_chunk, count)
                positions = stream.positions(values[:count])
                for i in range(count):
                    timestamp = float(stamps[i])
                    phase, measured = stream.step(positions[i], timestamp)
                    sample[0, : stream.n] = phase
                    if cfg.lsl.valid_channels:
                        sample[0, stream.n :] = measured
                    outlet.push_chunk(sample, timestamp)
                    stream.record_latency(time.perf_counter() - arrived)
            reason = _limits_reached(cfg, stream, started)
    except (KeyboardInterrupt, cli.Stopped):
        reason = "interrupted"
    finally:
        if outlet.have_consumers():
            time.sleep(LINGER_S)  # let the last phases reach the consumers before the outlet goes
        del outlet
        inlet.close_stream()
    return stream.summary(f"from {where} to {out_info.name()!r}", reason)


# --------------------------------------------------------------------------- entry point


def run(cfg: StreamConfig, stdin: TextIO | None = None, stdout: TextIO | None = None) -> str:
    if cfg.source == "stdin":
        return run_stdin(cfg, stdin or sys.stdin, stdout or sys.stdout)
    return run_lsl(cfg)


def _run_until_stopped(cfg: StreamConfig) -> str:
    try:
        return run(cfg)
    except (KeyboardInterrupt, cli.Stopped):
        return "stream: no samples; stopped: interrupted before the first sample"


def main(argv: list[str] | None = None) -> int:
    """:func:`phase_rl.cli.main_until_stopped`: the summary on stderr (stdout is data), SIGTERM as Ctrl-C."""
    return cli.main_until_stopped(COMMAND, lambda args: _run_until_stopped(parse(args)), argv)


if __name__ == "__main__":
    sys.exit(main())
