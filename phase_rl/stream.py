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
import re
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np

from phase_rl import cli
from phase_rl.cli import option
from phase_rl.data.recordings import UNITS, marker_keys, select
from phase_rl.errors import PhaseRLError

#: Longer spellings of the length units that channel metadata uses (XDF MoCap: "millimeters").
UNIT_ALIASES = {
    **UNITS,
    "millimeter": 1e-3, "millimeters": 1e-3, "millimetre": 1e-3, "millimetres": 1e-3,
    "centimeter": 1e-2, "centimeters": 1e-2, "centimetre": 1e-2, "centimetres": 1e-2,
    "meter": 1.0, "meters": 1.0, "metre": 1.0, "metres": 1.0,
}  # fmt: skip

#: A label ``<marker><separator>[pos[ition]]<axis>``: HAN1_X, HAN1:X, HAN1 X, HAN1.x, RH-PosX.
_LABEL_RE = re.compile(r"^(?P<marker>.*?\S)[\s_:.\-/]+(?:pos(?:ition)?[\s_]?)?(?P<axis>[xyz])$", re.IGNORECASE)
#: A bare axis label (``x``, ``PosX``): the marker has no name of its own.
_BARE_AXIS_RE = re.compile(r"^(?:pos(?:ition)?[\s_]?)?(?P<axis>[xyz])$", re.IGNORECASE)
#: A numbered axis label of a plain header: x1, y1, z1, x2, ...
_NUMBERED_AXIS_RE = re.compile(r"^(?P<axis>[xyz])[\s_]?(?P<marker>\d+)$", re.IGNORECASE)
#: An XDF MoCap channel ``<type>``: PositionX, Position_X, X.
_TYPE_RE = re.compile(r"^(?:pos(?:ition)?[\s_]?)?(?P<axis>[xyz])$", re.IGNORECASE)

#: The relative difference between the stream's rate and the estimator's that is accepted.
RATE_TOLERANCE = 0.01
#: Time steps (in periods) above which the summary counts a jump (dropped frames?).
JUMP_PERIODS = 1.5
#: Latencies kept for the summary's median and p99 (the most recent ones).
LATENCY_HISTORY = 1 << 17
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
    backend: str = option("torch", "torch, compile or onnxruntime: the same step, compiled or exported (docs/export.md)")
    lsl: LslOptions = field(default_factory=LslOptions)


BACKENDS = ("torch", "compile", "onnxruntime")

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


# --------------------------------------------------------------------------- channel layout


@dataclass(frozen=True)
class Layout:
    """Which input channels hold which marker's x, y, z, and their scale to metres."""

    markers: tuple[str, ...]
    columns: np.ndarray  # [n, 3] channel index of x, y, z
    scales: np.ndarray  # [n, 3] metres per unit of those channels
    skipped: tuple[str, ...] = ()  # the markers of the input that markers= did not select


def _channel_position(label: str, marker_tag: str = "", type_tag: str = "") -> tuple[str, str] | None:
    """``(marker, axis)`` of a position channel, or None for another channel (quaternion, residual...)."""
    label, marker_tag, type_tag = label.strip(), marker_tag.strip(), type_tag.strip()
    axis = None
    marker = marker_tag or None
    if type_tag:
        match = _TYPE_RE.match(type_tag)
        if not match:
            return None  # e.g. OrientationA, Residual
        axis = match["axis"].lower()
    for pattern in (_LABEL_RE, _NUMBERED_AXIS_RE, _BARE_AXIS_RE):
        match = pattern.match(label)
        if match:
            if axis is None:
                axis = match["axis"].lower()
            if marker is None:
                marker = match.groupdict().get("marker") or ""
            break
    if axis is None:
        return None
    return (label if marker is None else marker), axis


def _length_scale(where: str, unit: str | None) -> float | None:
    """Metres per unit of a unit name; None if absent."""
    if unit is None or not unit.strip():
        return None
    scale = UNIT_ALIASES.get(unit.strip().lower())
    if scale is None:
        raise PhaseRLError(f"{where}: unit {unit.strip()!r} is not a length unit ({', '.join(UNITS)})")
    return scale


def channel_layout(
    where: str,
    count: int,
    labels: list[str] | None = None,
    units: list[str] | None = None,
    wanted: list[str] | None = None,
    default_unit: str | None = None,
    marker_tags: list[str] | None = None,
    type_tags: list[str] | None = None,
) -> Layout:
    """The markers of ``count`` channels, from their labels (LSL metadata or a stdin header).

    Channels whose labels name a marker and an axis (``HAN1_X``, ``HAN1:X``, ``x1``, or
    XDF MoCap ``<marker>`` + ``<type>PositionX``) are grouped by marker, in channel order;
    other channels are ignored. Without any complete x, y, z marker, every consecutive
    triple of channels is a marker named ``1``, ``2``, .... ``wanted`` selects markers by
    name (a ``Subject:HAN1`` marker answers to ``HAN1`` too).
    """
    labels = list(labels or [""] * count)
    marker_tags = list(marker_tags or [""] * count)
    type_tags = list(type_tags or [""] * count)
    groups: dict[str, dict[str, int]] = {}
    for index, (label, marker_tag, type_tag) in enumerate(zip(labels, marker_tags, type_tags)):
        position = _channel_position(label or "", marker_tag or "", type_tag or "")
        if position is None:
            continue
        marker, axis = position
        axes = groups.setdefault(marker, {})
        if axis in axes:
            raise PhaseRLError(
                f"{where}: channels {axes[axis] + 1} and {index + 1} are both {axis} of marker {marker or '(unnamed)'!r}"
            )
        axes[axis] = index
    complete = {m: a for m, a in groups.items() if len(a) == 3}
    if complete:
        names = list(complete)
        columns = [[complete[m][a] for a in "xyz"] for m in names]
    elif count >= 3 and count % 3 == 0:
        names = [str(k + 1) for k in range(count // 3)]
        columns = [[3 * k, 3 * k + 1, 3 * k + 2] for k in range(count // 3)]
    else:
        raise PhaseRLError(
            f"{where}: {count} channels, neither labelled as marker x, y, z (e.g. HAN1_X) nor a multiple of 3"
        )
    if wanted is not None:
        if not complete:
            for w in wanted:
                if w not in names:
                    raise PhaseRLError(
                        f"{where}: no marker {w!r}: the channels carry no marker labels, so the markers are "
                        f"the channel triples {', '.join(names)}"
                    )
        picks = [select(where, names, w, marker_keys) for w in wanted]
        if len(set(picks)) != len(picks):
            raise PhaseRLError(f"{where}: markers={list(wanted)} names the same marker twice")
        skipped = tuple(name for i, name in enumerate(names) if i not in picks)
        names, columns = [names[i] for i in picks], [columns[i] for i in picks]
    else:
        skipped = ()
    units = list(units or [""] * count)
    fallback = _length_scale(f"{where}: unit={default_unit}", default_unit)
    scales = []
    for name, cols in zip(names, columns):
        row = []
        for c in cols:
            scale = _length_scale(f"{where}: channel {c + 1} ({labels[c] or name})", units[c])
            if scale is None:
                if fallback is None:
                    raise PhaseRLError(
                        f"{where}: channel {c + 1} ({labels[c] or 'marker ' + name}) states no unit; pass unit=mm or unit=m"
                    )
                scale = fallback
            row.append(scale)
        scales.append(row)
    return Layout(tuple(names), np.asarray(columns, dtype=np.intp), np.asarray(scales, dtype=np.float64), skipped)


def check_rate(where: str, rate: float, model_rate: float) -> None:
    """The estimator only runs at the rate it was trained at (within 1 %)."""
    if not (math.isfinite(rate) and abs(rate - model_rate) <= RATE_TOLERANCE * model_rate):
        raise PhaseRLError(
            f"{where} {rate:g} Hz, but the estimator runs at {model_rate:g} Hz; resample to {model_rate:g} Hz upstream"
            + (" (or pass rate= if t is not in seconds)" if where.startswith("stdin") else "")
        )


# --------------------------------------------------------------------------- the one loop body


class PhaseStream:
    """Channels of one input sample in, phase and ``measured`` flag of each marker out.

    The same for every source: select and scale the marker channels (metres, exact zeros
    as gaps), then :meth:`OnlinePhaseEstimator.step`. Also keeps the run's statistics.
    """

    def __init__(self, online, layout: Layout, zeros_are_gaps: bool = True):
        self.online, self.layout, self.zeros_are_gaps = online, layout, zeros_are_gaps
        self.n = len(layout.markers)
        online.reset(self.n)
        self.samples = 0
        self.first_phase: int | None = None
        self.extrapolated = 0
        self.jumps = 0
        self.last_time: float | None = None
        self.latencies = np.zeros(LATENCY_HISTORY)
        self.timed = 0
        self.max_chunk = 0
        self.started = time.perf_counter()

    def positions(self, values: np.ndarray) -> np.ndarray:
        """``[..., n, 3]`` metres of channel values ``[..., C]``."""
        positions = np.asarray(values, dtype=np.float64)[..., self.layout.columns] * self.layout.scales
        if self.zeros_are_gaps:
            positions[(positions == 0).all(-1)] = np.nan
        return positions

    def step(self, position: np.ndarray, t: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Phases ``[n]`` (float32, NaN in warm-up) and measured flags ``[n]`` of one sample ``[n, 3]``."""
        phase = self.online.step(position)
        measured = self.online.measured.cpu().numpy()
        if self.first_phase is None and np.isfinite(phase).any():
            self.first_phase = self.samples
        self.extrapolated += int((np.isfinite(phase) & ~measured).sum())
        if t is not None:
            if self.last_time is not None and t - self.last_time > JUMP_PERIODS / self.online.rate:
                self.jumps += 1
            self.last_time = t
        self.samples += 1
        return phase, measured

    def record_latency(self, seconds: float) -> None:
        """Keep the time one sample took from its arrival to its phase's output (after warm-up only:
        the warm-up's samples only fill the calibration buffer)."""
        if self.first_phase is not None:
            self.latencies[self.timed % LATENCY_HISTORY] = seconds
            self.timed += 1

    def summary(self, source: str, reason: str) -> str:
        elapsed = time.perf_counter() - self.started
        kept = self.latencies[: min(self.timed, LATENCY_HISTORY)]
        names = ", ".join(m or "(unnamed)" for m in self.layout.markers)
        parts = [f"stream: {self.samples} samples x {self.n} markers ({names}) {source} in {elapsed:.1f} s"]
        if self.layout.skipped:
            parts.append(f"skipped markers {', '.join(m or '(unnamed)' for m in self.layout.skipped)} (not in markers=)")
        parts.append(f"first phase at sample {self.first_phase}" if self.first_phase is not None else "no phase yet (warm-up)")
        parts.append(f"{self.extrapolated} marker-samples extrapolated through gaps")
        if self.jumps:
            parts.append(f"{self.jumps} time steps > {JUMP_PERIODS:g} periods (dropped frames?)")
        if len(kept):
            median, p99 = np.percentile(kept, [50, 99]) * 1e3
            parts.append(f"added latency median {median:.3f} ms, p99 {p99:.3f} ms (after warm-up)")
        if self.max_chunk:
            parts.append(f"largest backlog {self.max_chunk} samples")
        parts.append(f"stopped: {reason}")
        return "; ".join(parts)


def _load(cfg: StreamConfig):
    import torch

    from phase_rl.serving.online import OnlinePhaseEstimator

    torch.set_num_threads(max(1, cfg.threads))
    return OnlinePhaseEstimator.from_checkpoint(
        cfg.checkpoint, calibration_samples=cfg.calibration.samples, backend=cfg.backend
    )


class _Stop(Exception):
    """SIGTERM: stop as Ctrl-C does."""


def _limits_reached(cfg: StreamConfig, stream: PhaseStream, started: float) -> str | None:
    if cfg.max_samples is not None and stream.samples >= cfg.max_samples:
        return f"max_samples={cfg.max_samples} reached"
    if cfg.duration_s is not None and time.perf_counter() - started >= cfg.duration_s:
        return f"duration_s={cfg.duration_s:g} reached"
    return None


# --------------------------------------------------------------------------- stdin


def _float_cell(line: int, col: int, cell: str) -> float:
    if not cell or cell.lower() == "nan":
        return math.nan
    try:
        value = float(cell)
    except ValueError:
        shown = cell if len(cell) <= 40 else cell[:40] + "..."
        raise PhaseRLError(f"stdin line {line}: column {col + 1}: {shown!r} is not a number") from None
    if not math.isfinite(value):
        raise PhaseRLError(f"stdin line {line}: column {col + 1}: {cell!r} is not a position (nan or an empty field marks a gap)")
    return value


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _format(value: float) -> str:
    return "nan" if value != value else f"{value:.6f}"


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
                if labels is None and not _is_number(cells[0]):
                    labels = cells[1:]  # the header: its labels name the markers
                    continue
                if len(cells) < 4 or (len(cells) - 1) % 3:
                    raise PhaseRLError(f"stdin line {number}: {len(cells)} fields; expected t,x,y,z (or t and 3 per marker)")
                if labels is not None and len(labels) != len(cells) - 1:
                    raise PhaseRLError(f"stdin line {number}: {len(cells)} fields, but the header has {len(labels) + 1}")
                ncols = len(cells)
            elif len(cells) != ncols:
                raise PhaseRLError(f"stdin line {number}: {len(cells)} fields, expected {ncols} as on the first data line")
            t = _float_cell(number, 0, cells[0])
            if math.isnan(t):
                raise PhaseRLError(f"stdin line {number}: column 1: t is missing")
            values = np.array([_float_cell(number, c, cells[c]) for c in range(1, ncols)])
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
            stdout.write(cells[0] + "," + ",".join(f"{_format(p)},{int(m)}" for p, m in zip(phase.tolist(), measured)) + "\n")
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
    except (KeyboardInterrupt, _Stop):
        reason = "interrupted"
    if stream is None:
        if reason != "end of input":
            return f"stream: no samples from stdin; stopped: {reason}"
        raise PhaseRLError(f"stdin: no data lines ({number} lines read); expected t,x,y,z lines")
    return stream.summary("from stdin", reason)


# --------------------------------------------------------------------------- LSL


def _pylsl():
    """pylsl, with liblsl's own log limited to fatal messages unless the user has an lsl_api.cfg."""
    try:
        import pylsl
    except (ImportError, RuntimeError, OSError) as error:
        raise PhaseRLError(f"source=lsl needs pylsl with liblsl (pip install 'phase_rl[stream]'): {error}") from None
    configs = [os.environ.get("LSLAPICFG", ""), "lsl_api.cfg", os.path.expanduser("~/lsl_api/lsl_api.cfg"), "/etc/lsl_api/lsl_api.cfg"]
    if not any(path and os.path.isfile(path) for path in configs):
        try:  # only effective before liblsl's first use; a user's config file is never overridden
            pylsl.util.set_config_content("[log]\nlevel = -3\n")
        except (AttributeError, NotImplementedError):
            pass
    return pylsl


def _quote(value: str) -> str:
    return f'"{value}"' if "'" in value else f"'{value}'"


def _predicate(options: LslOptions) -> tuple[str, str]:
    """The XPath predicate that resolves the input stream, and its description for messages."""
    terms, words = [], []
    if options.name is not None:
        terms.append(f"name={_quote(options.name)}")
        words.append(f"name {options.name!r}")
    if options.type is not None:
        lower = "translate(type,'ABCDEFGHIJKLMNOPQRSTUVWXYZ','abcdefghijklmnopqrstuvwxyz')"
        terms.append(f"{lower}={_quote(options.type.lower())}")
        words.append(f"type {options.type!r}")
    if options.source_id is not None:
        terms.append(f"source_id={_quote(options.source_id)}")
        words.append(f"source_id {options.source_id!r}")
    if not terms:
        return "count(name)>0", "any LSL stream"
    return " and ".join(terms), "an LSL stream with " + " and ".join(words)


def _describe(info) -> str:
    return f"{info.name()} (type {info.type()}, {info.channel_count()} channels, on {info.hostname()})"


def resolve_input(pylsl, options: LslOptions):
    predicate, wanted = _predicate(options)
    found = pylsl.resolve_bypred(predicate, 1, options.timeout_s)
    if not found:
        seen = pylsl.resolve_streams(wait_time=min(1.0, max(options.timeout_s, 0.1)))
        listing = "; streams seen: " + ", ".join(_describe(i) for i in seen) if seen else "; no LSL streams seen at all"
        raise PhaseRLError(f"no LSL input: found no {wanted.removeprefix('an ')} in {options.timeout_s:g} s{listing}")
    if len({(i.uid()) for i in found}) > 1:
        raise PhaseRLError(
            f"lsl: several streams match ({', '.join(_describe(i) for i in found)}); pass lsl.name= or lsl.source_id="
        )
    return found[0]


def _channel_metadata(info) -> tuple[list[str], list[str], list[str], list[str]]:
    """Labels, units, XDF ``marker`` and ``type`` tags of the channels, from ``desc/channels``."""
    count = info.channel_count()
    labels, units, markers, types = [""] * count, [""] * count, [""] * count, [""] * count
    channel = info.desc().child("channels").child("channel")
    for index in range(count):
        if channel.empty():
            break
        labels[index] = channel.child_value("label")
        units[index] = channel.child_value("unit")
        markers[index] = channel.child_value("marker")
        types[index] = channel.child_value("type")
        channel = channel.next_sibling("channel")
    return labels, units, markers, types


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
    pylsl = _pylsl()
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
    labels, units, markers, types = _channel_metadata(info)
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
    except (KeyboardInterrupt, _Stop):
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


def _terminate(signum, frame):
    raise _Stop()


def _run_until_stopped(cfg: StreamConfig) -> str:
    try:
        return run(cfg)
    except (KeyboardInterrupt, _Stop):
        return "stream: no samples; stopped: interrupted before the first sample"


def main(argv: list[str] | None = None) -> int:
    """:func:`phase_rl.cli.main`, with the summary on stderr (stdout is data) and SIGTERM as Ctrl-C."""
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if in_main else None
    try:
        return cli.main(COMMAND, lambda args: _run_until_stopped(parse(args)), argv, summary=sys.stderr)
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
