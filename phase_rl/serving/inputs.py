"""Live inputs: the marker layout of a motion-capture stream's channels, the LSL inlet, stdin cells,
and the one loop body that turns a sample of channels into phases (:class:`PhaseStream`).

Shared by the live commands (``python -m phase_rl.stream``, ``python -m phase_rl.agent``), so
that both read channel labels, units, rates and gaps the same way (docs/streaming.md).
"""

from __future__ import annotations

import math
import os
import re
import time
from dataclasses import dataclass

import numpy as np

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



# --------------------------------------------------------------------------- stdin cells

def float_cell(line: int, col: int, cell: str) -> float:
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


def is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def format_value(value: float) -> str:
    return "nan" if value != value else f"{value:.6f}"



# --------------------------------------------------------------------------- LSL

def load_pylsl():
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


def _predicate(options) -> tuple[str, str]:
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


def resolve_input(pylsl, options):
    """The one LSL stream that ``options`` (``name``, ``type``, ``source_id``, ``timeout_s``) names;
    a one-line error listing the streams seen if there is none, or several."""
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


def channel_metadata(info) -> tuple[list[str], list[str], list[str], list[str]]:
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
