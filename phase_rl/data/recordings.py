"""Readers of motion-capture recordings: one marker of one file -> a `Trajectory`.

Supported layouts
-----------------
* Vicon Nexus trajectory CSV (``TRAJECTORIES`` section): :func:`read_vicon_csv`.
* Vicon rigid-body "Objects" CSV export: :func:`read_objects_csv`.
* C3D (needs the optional ``ezc3d``): :func:`read_c3d`.
* Plain CSV with a ``t,x,y,z`` or ``x,y,z`` header: :func:`read_plain_csv`.
* NumPy ``.npz`` with a ``positions`` array: :func:`read_npz`.

:func:`read_recording` picks the reader from the extension and the first lines,
:func:`read_folder` reads every recording of a folder and :func:`list_markers` tells
which markers a file holds.

Every reader returns positions in metres, NaN where the marker was occluded, on a
uniform time axis. Anything wrong with a file is a :class:`~phase_rl.errors.RecordingError`
whose one-line message names the file (and the line and column where there is one), so
that the entry points can print it as ``error: <message>``.

Units and rates written in a file always win; the ``unit=`` and ``rate=`` arguments only
fill in what a file does not state (so one call can read a folder of mixed files).
``extra["unit_from"]`` says where a trajectory's unit came from (``file``, ``unit=`` or the
reader's ``default``), and :func:`check_scale` refuses a movement whose extent does not fit
its unit (an NPZ in mm without a ``unit`` key, read as metres).
"""

from __future__ import annotations

import csv
import functools
import math
import re
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from phase_rl.data.trajectory import Trajectory
from phase_rl.errors import RecordingError

__all__ = [
    "read_recording",
    "read_folder",
    "list_markers",
    "read_vicon_csv",
    "read_objects_csv",
    "read_c3d",
    "read_plain_csv",
    "read_npz",
    "parse_name",
    "select",
    "marker_keys",
    "check_scale",
    "extent",
    "SUPPORTED_SUFFIXES",
    "MAX_ABS_POSITION_M",
    "PLAUSIBLE_EXTENT_M",
    "MAX_FRAME_GAP",
]

#: File extensions that :func:`read_recording` / :func:`read_folder` understand.
SUPPORTED_SUFFIXES = (".csv", ".c3d", ".npz")

#: Metres per unit of the length units a file (or ``unit=``) may name.
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}

#: A coordinate farther than this from the origin (metres) is a corrupt value, not a position.
MAX_ABS_POSITION_M = 1e6

#: The extent of a movement (metres along its main direction, 1st to 99th percentile of
#: the seen samples) outside of which :func:`check_scale` takes the unit to be wrong:
#: a hand oscillating over hundreds of metres is in mm read as metres, over microns the reverse.
PLAUSIBLE_EXTENT_M = (1e-3, 10.0)

#: The longest run of missing frame numbers that is filled with NaN rows; a longer jump
#: is reported as a corrupt frame number rather than allocated.
MAX_FRAME_GAP = 1_000_000

_NAME_RE = re.compile(r"^g(\d+)_p(\d+)_(.+?)_t(\d+)(?:[_\-. ].*)?$", re.IGNORECASE)


# --------------------------------------------------------------------------- helpers


def _fail(where: object, what: str) -> RecordingError:
    """A one-line RecordingError ``<where>: <what>`` (newlines in ``what`` are flattened)."""
    what = " ".join(str(what).split())
    return RecordingError(f"{where}: {what}")


def _show(cell: str, limit: int = 40) -> str:
    """``repr`` of a cell for a message, shortened so that one bad cell keeps it one line."""
    if len(cell) > limit:
        cell = cell[:limit] + "..."
    return repr(cell)


def _guard(func):
    """Turn stray numpy/OS/value errors of a reader into a RecordingError naming the file.

    The readers raise their own, more precise errors for everything they anticipate;
    this is the safety net that keeps the promise "only RecordingError escapes".
    """

    @functools.wraps(func)
    def wrapper(path, *args, **kwargs):
        try:
            return func(path, *args, **kwargs)
        except RecordingError:
            raise
        except FileNotFoundError as exc:
            raise _fail(path, "no such file") from exc
        except IsADirectoryError as exc:
            raise _fail(path, "is a folder, not a recording (use read_folder)") from exc
        except UnicodeDecodeError as exc:
            raise _decode_error(path, exc) from exc
        except csv.Error as exc:
            raise _fail(path, f"is not a readable CSV file ({exc})") from exc
        except OSError as exc:
            raise _fail(path, f"cannot be read ({exc.strerror or exc})") from exc
        except (ValueError, TypeError, IndexError, KeyError, OverflowError) as exc:
            raise _fail(path, f"cannot be read ({type(exc).__name__}: {exc})") from exc

    return wrapper


def _decode_error(path, exc: UnicodeDecodeError) -> RecordingError:
    """Where the first non-UTF-8 byte of a file is (the decoder only knows its chunk)."""
    bad = exc.object[exc.start : exc.start + 1]
    try:
        data = Path(path).read_bytes()
        data.decode("utf-8-sig")
    except UnicodeDecodeError as full:
        line = data.count(b"\n", 0, full.start) + 1
        return _fail(f"{path}:{line}", f"byte {full.object[full.start]:#04x} is not UTF-8 text")
    except OSError:
        pass
    return _fail(path, f"byte {bad[0]:#04x} is not UTF-8 text" if bad else "is not UTF-8 text")


def parse_name(path: str | Path) -> dict:
    """Protocol metadata from a file name of the form ``g<G>_p<P>_<condition>_t<T>``.

    Returns ``{"group", "participant", "condition", "trial"}`` (ints and a string), or an
    empty dict when the stem does not follow the pattern (the metadata stays ``None``).
    Anything after the trial number that starts with ``_``, ``-``, ``.`` or a space is
    ignored, e.g. ``g1_p2_coupled_t3_raw.csv``.
    """
    match = _NAME_RE.match(Path(path).stem)
    if not match:
        return {}
    g, p, condition, t = match.groups()
    return {"group": int(g), "participant": int(p), "condition": condition, "trial": int(t)}


def _make(path, positions: np.ndarray, rate: float, marker: str, **extra) -> Trajectory:
    """The Trajectory of a reader: metadata from the name, then `require_data` (>= 2 seen)."""
    traj = Trajectory(
        positions=positions,
        rate=float(rate),
        source=str(path),
        marker=marker,
        extra=extra,
        **parse_name(path),
    )
    return traj.require_data()


def _unit_scale(where: str, unit: str | None, default: str) -> tuple[str, float]:
    """``(unit, metres per unit)`` of a unit name; ``None``/empty means ``default``."""
    name = (unit or default).strip()
    key = name.lower()
    if key not in UNITS:
        raise _fail(where, f"unit {_show(name)} is not one of {', '.join(UNITS)}")
    return key, UNITS[key]


def _unit_from(stated: bool, given: str | None) -> str:
    """Where a unit came from, for ``extra["unit_from"]``: the file, ``unit=`` or the reader's default."""
    return "file" if stated else "unit=" if given else "default"


def _check_rate(where: str, value: object) -> float:
    try:
        rate = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        rate = math.nan
    if not math.isfinite(rate) or rate <= 0:
        raise _fail(where, f"sampling rate {_show(str(value))} is not a positive number")
    return rate


def _check_magnitude(path, positions: np.ndarray, locate) -> None:
    """Reject inf and |value| > MAX_ABS_POSITION_M; ``locate(row, axis)`` words the place."""
    with np.errstate(invalid="ignore"):
        bad = np.isinf(positions) | (np.abs(positions) > MAX_ABS_POSITION_M)
    if bad.any():
        row, axis = np.argwhere(bad)[0]
        raise _fail(
            locate(int(row), int(axis)),
            f"value {positions[row, axis]:g} m is not a plausible position (|x| > {MAX_ABS_POSITION_M:g} m)",
        )


def select(path, names: Sequence[str], wanted: str | None, keys, what: str = "marker") -> int:
    """Index of the name that ``wanted`` designates.

    ``keys(name)`` lists the spellings a name answers to (full name first). With
    ``wanted=None`` a file with one name gives it; several names need ``marker=``.
    """
    listing = ", ".join(names)
    if not names:
        raise _fail(path, f"has no {what}s")
    if wanted is None:
        if len(names) == 1:
            return 0
        raise _fail(path, f"has several {what}s, pass marker= to choose one; {what}s: {listing}")
    exact = [i for i, n in enumerate(names) if n == wanted]
    if len(exact) == 1:
        return exact[0]
    hits = [i for i, n in enumerate(names) if wanted in keys(n)]
    if len(hits) == 1:
        return hits[0]
    if len(hits) > 1:
        raise _fail(path, f"{what} {wanted!r} is ambiguous: {', '.join(names[i] for i in hits)}")
    raise _fail(path, f"no {what} {wanted!r}; {what}s: {listing}")


def marker_keys(name: str) -> tuple[str, ...]:
    """``Subject:HAN1`` answers to itself and to ``HAN1``."""
    return (name, name.rsplit(":", 1)[-1].strip())


def _object_keys(name: str) -> tuple[str, ...]:
    """``Global Angle right_hand:right_hand`` answers to itself, ``right_hand`` (after
    the colon) and ``right_hand`` (last word before it)."""
    head, _, tail = name.rpartition(":")
    words = (head or name).split()
    return (name, tail.strip(), words[-1] if words else name)


def _check_duplicates(where: str, names: Sequence[str], what: str = "marker") -> None:
    seen: dict[str, int] = {}
    for i, n in enumerate(names):
        if n in seen:
            raise _fail(where, f"{what} name {n!r} appears twice; {what}s: {', '.join(names)}")
        seen[n] = i


# --------------------------------------------------------------------------- CSV core


def _rows(path) -> Iterator[tuple[int, list[str]]]:
    """``(line number, stripped cells)`` of a CSV file, lazily (an ANALOG section after
    the trajectories is never decoded). A UTF-8 BOM is dropped; blank lines give ``[]``."""
    with open(path, encoding="utf-8-sig", newline="") as handle:
        reader = csv.reader(handle)
        for cells in reader:
            yield reader.line_num, [c.strip() for c in cells]


def _blank(cells: Sequence[str]) -> bool:
    return not any(cells)


def _first_rows(path, n: int) -> list[tuple[int, list[str]]]:
    """The first ``n`` non-blank rows."""
    out = []
    for line, cells in _rows(path):
        if not _blank(cells):
            out.append((line, cells))
            if len(out) == n:
                break
    return out


def _number(path, line: int, col: int, cell: str) -> float:
    """A coordinate cell: blank -> NaN (occluded), else a float, else a located error."""
    if not cell:
        return math.nan
    try:
        return float(cell)
    except ValueError:
        raise _fail(f"{path}:{line}", f"column {col + 1}: {_show(cell)} is not a number") from None


def _frame_number(path, line: int, col: int, cell: str) -> int:
    try:
        return int(cell)
    except ValueError:
        pass
    try:
        value = float(cell)
    except ValueError:
        value = math.nan
    if math.isfinite(value) and value.is_integer():
        return int(value)
    raise _fail(f"{path}:{line}", f"column {col + 1}: {_show(cell)} is not a frame number")


def _read_frames(
    path,
    rows: Iterator[tuple[int, list[str]]],
    ncols: int,
    cols: Sequence[int],
    scales: Sequence[float],
    frame_col: int = 0,
) -> tuple[np.ndarray, int]:
    """Frame rows up to the first blank line -> ``([T, 3] metres, first frame number)``.

    Every row must have the ``ncols`` cells of the header (trailing empty cells beyond
    are tolerated); frame numbers must increase, and missing ones become NaN rows so
    the time axis stays uniform. A sample with any coordinate blank is occluded.
    """
    frames: list[int] = []
    values: list[tuple[float, float, float]] = []
    lines: list[int] = []
    for line, cells in rows:
        if _blank(cells):
            break  # end of the section: whatever follows (ANALOG, ...) is not ours
        if len(cells) < ncols:
            raise _fail(f"{path}:{line}", f"has {len(cells)} cells, expected {ncols} (truncated row?)")
        if len(cells) > ncols and any(cells[ncols:]):
            raise _fail(f"{path}:{line}", f"has {len(cells)} cells, expected {ncols}")
        frame = _frame_number(path, line, frame_col, cells[frame_col])
        if frames:
            step = frame - frames[-1]
            if step <= 0:
                raise _fail(f"{path}:{line}", f"frame {frame} after frame {frames[-1]} (frame numbers must increase)")
            if step > MAX_FRAME_GAP:
                raise _fail(f"{path}:{line}", f"frame {frame} after frame {frames[-1]}: a jump of more than {MAX_FRAME_GAP} frames")
        frames.append(frame)
        values.append(tuple(_number(path, line, c, cells[c]) for c in cols))  # type: ignore[misc]
        lines.append(line)
    if not frames:
        return np.empty((0, 3)), 0
    raw = np.asarray(values, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        metres = raw * np.asarray(scales, dtype=np.float64)
    _check_magnitude(path, metres, lambda r, a: f"{path}:{lines[r]}: column {cols[a] + 1}")
    metres[~np.isfinite(metres).all(axis=1)] = np.nan
    first = frames[0]
    positions = np.full((frames[-1] - first + 1, 3), np.nan)
    positions[np.asarray(frames) - first] = metres
    return positions, first


def _units_row(path, line: int, cells: Sequence[str], cols: Sequence[int], fallback: str | None, default: str):
    """Per-axis ``(unit names, metres per unit)`` from a units row (or the fallback)."""
    names, scales = [], []
    for c in cols:
        cell = cells[c] if c < len(cells) else ""
        where = f"{path}:{line}: column {c + 1}" if cell else str(path)
        name, scale = _unit_scale(where, cell or fallback, default)
        names.append(name)
        scales.append(scale)
    return names, scales


def _units_stated(table, cols: Sequence[int]) -> bool:
    """Whether the units row of a table states the unit of any of the columns ``cols``."""
    cells = table.units_cells or []
    return any(c < len(cells) and cells[c] for c in cols)


def _is_units_row(cells: Sequence[str]) -> bool:
    """A units row (``,mm,mm,mm`` or ``,,rad,...``) has no frame number and some text."""
    return bool(cells) and cells[0] == "" and any(cells)


def _take_units_row(rows):
    """``(line, cells, rows)`` of an optional units row right after the header (None, None if absent)."""
    first, rows = _peek(rows)
    if first is not None and _is_units_row(first[1]):
        next(rows)
        return first[0], first[1], rows
    return None, None, rows


# --------------------------------------------------------------------------- Vicon Nexus


class _Table:
    """The parsed header of a Vicon CSV section: names, their x/y/z columns, the rows left."""

    def __init__(self, path, kind: str, rate: float, names, xyz, ncols, units_cells, units_line, rows):
        self.path, self.kind, self.rate = path, kind, rate
        self.names, self.xyz, self.ncols = names, xyz, ncols
        self.units_cells, self.units_line, self.rows = units_cells, units_line, rows


def _next_row(path, rows, expected: str) -> tuple[int, list[str]]:
    for line, cells in rows:
        return line, cells
    raise _fail(path, f"ends before {expected}")


def _peek(rows):
    """``(first item or None, iterator that still yields it)``."""
    for item in rows:

        def chain():
            yield item
            yield from rows

        return item, chain()
    return None, iter(())


def _vicon_table(path) -> _Table:
    """Header of the TRAJECTORIES section of a Nexus CSV."""
    rows = _rows(path)
    seen_any = False
    for line, cells in rows:
        if _blank(cells):
            continue
        if not seen_any:
            seen_any = True
            if cells[0].lower() == "objects":
                raise _fail(path, "expected a Vicon Nexus trajectory export (a 'TRAJECTORIES' line); this is an Objects export (use read_objects_csv)")
        if cells[0].lower() == "trajectories" and not any(cells[1:]):
            break
    else:
        if not seen_any:
            raise _fail(path, "is empty; expected a Vicon Nexus trajectory export")
        raise _fail(path, "expected a Vicon Nexus trajectory export: no 'TRAJECTORIES' line")

    line, cells = _next_row(path, rows, "the sampling rate line (e.g. '100.000000,Hz')")
    rate = _check_rate(f"{path}:{line}", cells[0] if cells else "")

    line, names_row = _next_row(path, rows, "the marker-name row")
    if names_row and names_row[0].lower() in ("field #", "frame"):
        raise _fail(f"{path}:{line}", "expected the marker-name row (e.g. ',SHO1,,,HAN1,,,'), found the 'Field #' row")
    if _blank(names_row) or names_row[0] != "":
        raise _fail(f"{path}:{line}", f"expected the marker-name row (e.g. ',SHO1,,,HAN1,,,'), found {_show(','.join(names_row))}")
    header_line, header = _next_row(path, rows, "the 'Field #,X,Y,Z,...' row")
    if not header or header[0].lower() not in ("field #", "frame"):
        raise _fail(f"{path}:{header_line}", f"expected the 'Field #,X,Y,Z,...' row, found {_show(','.join(header))}")

    names, xyz = [], []
    for c, name in enumerate(names_row):
        if not name:
            continue
        got = [h.upper() for h in header[c : c + 3]]
        if got != ["X", "Y", "Z"]:
            raise _fail(
                f"{path}:{header_line}",
                f"columns {c + 1}-{c + 3} under marker {name!r} are {_show(','.join(header[c : c + 3]))}, expected X,Y,Z",
            )
        names.append(name)
        xyz.append((c, c + 1, c + 2))
    if not names:
        raise _fail(f"{path}:{line}", "the marker-name row names no markers")
    _check_duplicates(str(path), names)

    units_line, units_cells, rows = _take_units_row(rows)
    return _Table(path, "vicon", rate, names, xyz, len(header), units_cells, units_line, rows)


@_guard
def read_vicon_csv(path: str | Path, marker: str | None = None, *, unit: str | None = None) -> Trajectory:
    """Read one marker of a Vicon Nexus trajectory CSV export.

    Parameters
    ----------
    path : str or Path
        A file with a ``TRAJECTORIES`` line, the rate (``100.000000,Hz``), a marker-name
        row (``,SHO1,,,HAN1,,,``), a ``Field #,X,Y,Z,...`` row, optionally a units row
        (``,mm,mm,mm``) and the frame rows. Other sections after a blank line are ignored.
    marker : str, optional
        The marker name, with or without its ``Subject:`` prefix. May be omitted when
        the file has a single marker.
    unit : {"mm", "cm", "m"}, optional
        Unit when the file has no units row (default mm); a units row always wins.

    Returns
    -------
    Trajectory
        Positions in metres, NaN where a cell was blank. Missing frame numbers are filled
        with NaN rows, so row ``i`` is frame ``first_frame + i`` (``extra["first_frame"]``).
    """
    table = _vicon_table(path)
    index = select(path, table.names, marker, marker_keys)
    cols = table.xyz[index]
    units, scales = _units_row(path, table.units_line, table.units_cells or [], cols, unit, "mm")
    positions, first = _read_frames(path, table.rows, table.ncols, cols, scales)
    return _make(path, positions, table.rate, table.names[index], format="vicon", unit=units[0],
                 unit_from=_unit_from(_units_stated(table, cols), unit), first_frame=first)


# --------------------------------------------------------------------------- Objects


def _objects_table(path) -> _Table:
    """Header of a Vicon "Objects" (rigid body) export."""
    rows = _rows(path)
    first = None
    for line, cells in rows:
        if not _blank(cells):
            first = (line, cells)
            break
    if first is None:
        raise _fail(path, "is empty; expected a Vicon Objects export (first line 'Objects')")
    line, cells = first
    if cells[0].lower() != "objects":
        hint = "; this is a Nexus trajectory export (use read_vicon_csv)" if any(
            c and c[0].lower() == "trajectories" for _, c in _first_rows(path, 50)
        ) else ""
        raise _fail(f"{path}:{line}", f"expected a Vicon Objects export (first line 'Objects'), found {_show(','.join(cells))}{hint}")

    line, cells = _next_row(path, rows, "the sampling rate line")
    rate = _check_rate(f"{path}:{line}", cells[0] if cells else "")
    line, names_row = _next_row(path, rows, "the object-name row")
    header_line, header = _next_row(path, rows, "the 'Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ,...' row")
    if not header or header[0].lower() != "frame":
        raise _fail(f"{path}:{header_line}", f"expected the 'Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ,...' row, found {_show(','.join(header))}")

    starts = [c for c, name in enumerate(names_row) if name]
    if not starts:
        raise _fail(f"{path}:{line}", "the object-name row names no objects")
    names, xyz = [], []
    for k, c in enumerate(starts):
        end = starts[k + 1] if k + 1 < len(starts) else len(header)
        block = [h.upper() for h in header[c:end]]
        try:
            cols = tuple(c + block.index(axis) for axis in ("TX", "TY", "TZ"))
        except ValueError:
            raise _fail(
                f"{path}:{header_line}",
                f"columns {c + 1}-{end} under object {names_row[c]!r} have no TX,TY,TZ (found {_show(','.join(header[c:end]))})",
            ) from None
        names.append(names_row[c])
        xyz.append(cols)
    _check_duplicates(str(path), names, "object")

    units_line, units_cells, rows = _take_units_row(rows)
    return _Table(path, "objects", rate, names, xyz, len(header), units_cells, units_line, rows)


@_guard
def read_objects_csv(path: str | Path, name: str | None = None, *, unit: str | None = None) -> Trajectory:
    """Read the translation (TX, TY, TZ) of one rigid body of a Vicon "Objects" export.

    Parameters
    ----------
    path : str or Path
        A file whose first line is ``Objects`` (a UTF-8 BOM is fine), then the rate, an
        object-name row (``,,Global Angle belly:belly,,,,,,...``), a
        ``Frame,Sub Frame,RX,RY,RZ,TX,TY,TZ,...`` row, a units row and the frame rows.
    name : str, optional
        The object: its full name, the part after ``:`` or the last word before it (so
        ``right_hand`` selects ``Global Angle right_hand:right_hand``). May be omitted
        when the file has a single object.
    unit : {"mm", "cm", "m"}, optional
        Unit when the file has no units row (default mm).

    Returns
    -------
    Trajectory
        Translation in metres; the rotations are not read.
    """
    table = _objects_table(path)
    index = select(path, table.names, name, _object_keys, "object")
    cols = table.xyz[index]
    units, scales = _units_row(path, table.units_line, table.units_cells or [], cols, unit, "mm")
    positions, first = _read_frames(path, table.rows, table.ncols, cols, scales)
    return _make(path, positions, table.rate, table.names[index], format="objects", unit=units[0],
                 unit_from=_unit_from(_units_stated(table, cols), unit), first_frame=first)


# --------------------------------------------------------------------------- C3D


def _ezc3d(path):
    try:
        import ezc3d
    except ImportError as exc:
        raise _fail(path, "reading C3D files needs ezc3d: pip install phase_rl[c3d]") from exc
    return ezc3d


def _open_c3d(path):
    ezc3d = _ezc3d(path)
    if not Path(path).is_file():
        raise _fail(path, "no such file") if not Path(path).exists() else _fail(path, "is not a file")
    try:
        c3d = ezc3d.c3d(str(path))
        point = c3d["parameters"]["POINT"]
        labels = [str(label).strip() for label in point["LABELS"]["value"]]
    except Exception as exc:  # ezc3d raises bare RuntimeError/OSError/... on bad files
        raise _fail(path, f"is not a readable C3D file ({type(exc).__name__}: {exc})") from exc
    return c3d, point, labels


def _param(point, key: str):
    entry = point.get(key) if hasattr(point, "get") else None
    value = entry.get("value") if isinstance(entry, dict) else None
    if value is None or len(value) == 0:
        return None
    return value[0]


@_guard
def read_c3d(path: str | Path, marker: str | None = None, *, unit: str | None = None) -> Trajectory:
    """Read one marker of a C3D file (needs ``ezc3d``: ``pip install phase_rl[c3d]``).

    Parameters
    ----------
    path : str or Path
        A C3D file. The unit is POINT:UNITS, the rate POINT:RATE.
    marker : str, optional
        A POINT:LABELS entry, with or without a ``Subject:`` prefix. May be omitted
        when the file has a single marker.
    unit : {"mm", "cm", "m"}, optional
        Unit when POINT:UNITS is empty (default mm).

    Returns
    -------
    Trajectory
        Positions in metres; samples with a negative residual or all three coordinates
        exactly zero (the C3D conventions for "not seen") are NaN.
    """
    c3d, point, labels = _open_c3d(path)
    _check_duplicates(str(path), labels)
    index = select(path, labels, marker, marker_keys)
    stated = str(_param(point, "UNITS") or "").strip() or None
    unit_name, scale = _unit_scale(f"{path}: POINT:UNITS", stated, unit or "mm")
    rate = _param(point, "RATE")
    if rate is None:
        rate = c3d["header"]["points"]["frame_rate"]
    rate = _check_rate(f"{path}: POINT:RATE", rate)
    try:
        data = np.asarray(c3d["data"]["points"], dtype=np.float64)[:3, index, :].T.copy()
        residuals = c3d["data"].get("meta_points", {}).get("residuals")
        seen = np.ones(len(data), dtype=bool)
        if residuals is not None and np.size(residuals):
            seen &= ~(np.asarray(residuals, dtype=np.float64)[0, index, :] < 0)
        first = int(c3d["header"]["points"]["first_frame"])
    except Exception as exc:
        raise _fail(path, f"has unreadable point data ({type(exc).__name__}: {exc})") from exc
    seen &= ~(data == 0).all(axis=1)
    with np.errstate(over="ignore", invalid="ignore"):
        metres = data * scale
    _check_magnitude(path, metres, lambda r, a: f"{path}: marker {labels[index]!r} frame {first + r} axis {'xyz'[a]}")
    metres[~seen | ~np.isfinite(metres).all(axis=1)] = np.nan
    return _make(path, metres, rate, labels[index], format="c3d", unit=unit_name,
                 unit_from=_unit_from(stated is not None, unit), first_frame=first)


# --------------------------------------------------------------------------- plain CSV / NPZ

_PLAIN_HEADERS = {("t", "x", "y", "z"): True, ("time", "x", "y", "z"): True, ("x", "y", "z"): False}


def _plain_header(cells: Sequence[str]) -> bool | None:
    """True for ``t,x,y,z``, False for ``x,y,z``, None otherwise (trailing empties ok)."""
    key = tuple(c.lower() for c in cells)
    while key and not key[-1]:
        key = key[:-1]
    return _PLAIN_HEADERS.get(key)


def _plain_table(path, rows) -> tuple[int, bool]:
    """``(header line, has a t column)`` of a plain CSV, from its first non-blank row."""
    header = None
    for line, cells in rows:
        if not _blank(cells):
            header = (line, cells)
            break
    if header is None:
        raise _fail(path, "is empty; expected a CSV with header 't,x,y,z' or 'x,y,z'")
    line, cells = header
    has_t = _plain_header(cells)
    if has_t is None:
        names = [c.lower() for c in cells if c]
        twice = sorted({c for c in names if names.count(c) > 1})
        if twice:
            raise _fail(f"{path}:{line}", f"header {_show(','.join(cells))} repeats column {twice[0]!r}; expected 't,x,y,z' or 'x,y,z'")
        raise _fail(f"{path}:{line}", f"header {_show(','.join(cells))} is not 't,x,y,z' or 'x,y,z'")
    return line, has_t


def _plain_rows(path, rows, has_t: bool) -> tuple[list[float], list[tuple[float, ...]], list[int]]:
    """Times (if ``has_t``), ``(x, y, z)`` values and line numbers of the data rows of a plain CSV."""
    ncols = 4 if has_t else 3
    cols = (1, 2, 3) if has_t else (0, 1, 2)
    times: list[float] = []
    values: list[tuple[float, ...]] = []
    lines: list[int] = []
    blank_at = None
    for line, cells in rows:
        if _blank(cells):
            blank_at = blank_at or line
            continue
        if blank_at is not None:
            raise _fail(f"{path}:{blank_at}", "blank line inside the data")
        if len(cells) < ncols:
            raise _fail(f"{path}:{line}", f"has {len(cells)} cells, expected {ncols} (truncated row?)")
        if len(cells) > ncols and any(cells[ncols:]):
            raise _fail(f"{path}:{line}", f"has {len(cells)} cells, expected {ncols}")
        if has_t:
            t = _number(path, line, 0, cells[0])
            if not math.isfinite(t):
                raise _fail(f"{path}:{line}", f"column 1: time {_show(cells[0])} is not a finite number")
            times.append(t)
        values.append(tuple(_number(path, line, c, cells[c]) for c in cols))
        lines.append(line)
    return times, values, lines


def _rate_of_times(path, times: list[float], lines: list[int]) -> float | None:
    """The rate of a uniform ``t`` column (steps within 1 % of their median); None under 2 rows."""
    if len(times) < 2:
        return None  # too short to matter: require_data rejects it
    dt = np.diff(np.asarray(times))
    if (dt <= 0).any():
        k = int(np.argmax(dt <= 0))
        raise _fail(f"{path}:{lines[k + 1]}", f"t = {times[k + 1]:g} after t = {times[k]:g} (times must increase)")
    step = float(np.median(dt))
    off = np.abs(dt - step) > 0.01 * step
    if off.any():
        k = int(np.argmax(off))
        raise _fail(
            f"{path}:{lines[k + 1]}",
            f"t steps by {dt[k]:g} s where the median step is {step:g} s (t must be uniform within 1 %)",
        )
    return 1.0 / step


@_guard
def read_plain_csv(path: str | Path, unit: str | None = None, rate: float | None = None) -> Trajectory:
    """Read a plain CSV of one trajectory.

    Parameters
    ----------
    path : str or Path
        Header ``t,x,y,z`` (seconds; the rate is derived from ``t``, whose steps must be
        uniform within 1 %) or ``x,y,z`` (then ``rate`` is required). Blank or ``nan``
        coordinates are occluded samples; blank lines may only end the file.
    unit : {"mm", "cm", "m"}, optional
        Unit of x, y, z (default mm).
    rate : float, optional
        Sampling rate in Hz for an ``x,y,z`` file; ignored when there is a ``t`` column.
    """
    unit_name, scale = _unit_scale(f"{path}: unit=", unit, "mm")
    rows = _rows(path)
    _, has_t = _plain_table(path, rows)
    times, values, lines = _plain_rows(path, rows, has_t)
    if has_t:
        rate = _rate_of_times(path, times, lines) or rate or 1.0
    elif rate is None:
        raise _fail(path, "has no 't' column; pass rate= (Hz)")
    rate = _check_rate(f"{path}: rate", rate)

    cols = (1, 2, 3) if has_t else (0, 1, 2)
    raw = np.asarray(values, dtype=np.float64).reshape(-1, 3)
    with np.errstate(over="ignore", invalid="ignore"):
        metres = raw * scale
    _check_magnitude(path, metres, lambda r, a: f"{path}:{lines[r]}: column {cols[a] + 1}")
    metres[~np.isfinite(metres).all(axis=1)] = np.nan
    return _make(path, metres, rate, "", format="plain", unit=unit_name, unit_from=_unit_from(False, unit))


#: The first bytes of a zip archive (an .npz), of an empty one, and of a single .npy array.
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_NPY_MAGIC = b"\x93NUMPY"


def _npz_arrays(path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """``positions`` and the optional ``rate``, ``unit``, ``marker`` arrays of an .npz file."""
    with open(path, "rb") as handle:  # our handle: closed even when np.load fails
        magic = handle.read(6)
        if magic.startswith(_NPY_MAGIC):
            raise _fail(path, "is a single .npy array, expected an .npz with a 'positions' key")
        if not magic.startswith(_ZIP_MAGIC):
            raise _fail(path, "is empty, not an .npz file" if not magic else
                        "is not an .npz file (numpy.savez writes a zip archive; this is not one)")
        handle.seek(0)
        try:
            with np.load(handle, allow_pickle=False) as archive:
                keys = set(archive.files)
                if "positions" not in keys:
                    raise _fail(path, f"has no 'positions' array; keys: {', '.join(sorted(keys)) or 'none'}")
                return tuple(archive[k] if k in keys else None for k in ("positions", "rate", "unit", "marker"))
        except RecordingError:
            raise
        except ValueError as exc:
            if "pickle" in str(exc):  # numpy's message would suggest allow_pickle=, which is never safe here
                raise _fail(path, "holds arrays of Python objects, which are not read (save numeric arrays)") from exc
            raise _fail(path, f"is not a readable .npz file (ValueError: {exc})") from exc
        except Exception as exc:  # zipfile.BadZipFile, EOFError, ...
            raise _fail(path, f"is not a readable .npz file ({type(exc).__name__}: {exc})") from exc


@_guard
def read_npz(path: str | Path, rate: float | None = None, *, unit: str | None = None) -> Trajectory:
    """Read a NumPy ``.npz`` trajectory.

    Parameters
    ----------
    path : str or Path
        Keys ``positions`` (``[T, 3]``, NaN = occluded), optionally ``rate`` (Hz),
        ``unit`` (``"m"``, ``"cm"`` or ``"mm"``; default metres) and ``marker``.
        Pickled objects are refused.
    rate : float, optional
        Sampling rate when the file has no ``rate`` key.
    unit : {"mm", "cm", "m"}, optional
        Unit when the file has no ``unit`` key (default m).
    """
    raw, stated_rate, stated_unit, marker = _npz_arrays(path)
    if raw.dtype.kind not in "fiu" or raw.ndim != 2 or raw.shape[1] != 3:
        raise _fail(path, f"'positions' must be a [T, 3] numeric array, got {raw.dtype} {list(raw.shape)}")
    if stated_rate is not None:
        if np.size(stated_rate) != 1:
            raise _fail(path, f"'rate' must be one number, got shape {list(np.shape(stated_rate))}")
        rate = np.asarray(stated_rate).reshape(-1)[0].item()
    elif rate is None:
        raise _fail(path, "has no 'rate' key; pass rate= (Hz)")
    rate = _check_rate(f"{path}: rate", rate)
    given = unit
    if stated_unit is not None:
        if stated_unit.dtype.kind not in "US" or np.size(stated_unit) != 1:
            raise _fail(path, "'unit' must be one string (m, cm or mm)")
        unit = str(np.asarray(stated_unit).reshape(-1)[0])
    unit_name, scale = _unit_scale(f"{path}: unit", unit, "m")
    marker_name = ""
    if marker is not None and marker.dtype.kind == "U" and np.size(marker) == 1:
        marker_name = str(np.asarray(marker).reshape(-1)[0])
    with np.errstate(over="ignore", invalid="ignore"):
        metres = raw.astype(np.float64) * scale
    _check_magnitude(path, metres, lambda r, a: f"{path}: positions[{r}, {a}]")
    metres[~np.isfinite(metres).all(axis=1)] = np.nan
    return _make(path, metres, rate, marker_name, format="npz", unit=unit_name,
                 unit_from=_unit_from(stated_unit is not None, given))


# --------------------------------------------------------------------------- scale


def extent(positions: np.ndarray) -> float:
    """Metres a trajectory spans along its main direction (the first principal axis of its
    seen samples): the 1st to 99th percentile of the projections, so that a few corrupt
    samples do not count; NaN with fewer than two seen samples."""
    seen = positions[np.isfinite(positions).all(axis=1)]
    if len(seen) < 2:
        return math.nan
    centred = seen - seen.mean(axis=0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    low, high = np.percentile(centred @ axes[0], [1, 99])
    return float(high - low)


_FORMAT_NAMES = {"vicon": "Vicon CSV", "objects": "Objects CSV", "c3d": "C3D", "plain": "plain CSV", "npz": "NPZ"}


def check_scale(trajectory: Trajectory) -> Trajectory:
    """``trajectory``, or a one-line RecordingError if its extent (:func:`extent`) is outside
    :data:`PLAUSIBLE_EXTENT_M`: the unit is wrong (an NPZ in mm read as metres, a plain CSV in
    metres read as mm) or the marker does not move. The message names the ``unit=`` that fits."""
    span = extent(trajectory.positions)
    low, high = PLAUSIBLE_EXTENT_M
    if not math.isfinite(span) or low <= span <= high:
        return trajectory
    unit, origin = trajectory.extra.get("unit", "m"), trajectory.extra.get("unit_from")
    fmt = _FORMAT_NAMES.get(trajectory.extra.get("format"), "recording")
    read = {"file": "as the file states", "unit=": "as unit= says"}.get(origin, f"the file states none: the {fmt} default")
    raw = span / UNITS.get(unit, 1.0)
    order = ("mm", "cm", "m") if span > high else ("m", "cm", "mm")
    fits = [u for u in order if u != unit and low <= raw * UNITS[u] <= high]
    if origin == "file":
        hint = "is it the right marker (marker=)? unit= does not override a unit the file states"
    elif fits:
        hint = f"if the positions are in {fits[0]}, pass unit={fits[0]}"
    else:
        hint = "pass the unit of the positions (unit=mm, cm or m), or check that the marker moves"
    shown = f"{span:.3g} m" if span >= 0.1 else f"{span * 1000:.3g} mm"
    size = f"over {high:g} m" if span > high else f"under {low * 1000:g} mm"
    where = trajectory.source + (f":{trajectory.marker}" if trajectory.marker else "")
    raise _fail(where, f"the movement spans {shown} ({size}) along its main direction in {unit} ({read}); {hint}")


# --------------------------------------------------------------------------- dispatch


def _looks_plain(cells: Sequence[str]) -> bool:
    """A header made only of t/time/x/y/z names, e.g. a mistyped ``t,x,x,z``."""
    names = [c.lower() for c in cells if c]
    return len(names) >= 2 and all(c in ("t", "time", "x", "y", "z") for c in names)


def _csv_kind(path) -> str:
    """'objects', 'plain' or 'vicon' from the first lines of a CSV file."""
    first = None
    for line, cells in _rows(path):
        if _blank(cells):
            continue
        if first is None:
            first = cells
            if cells[0].lower() == "objects":
                return "objects"
            if _plain_header(cells) is not None or _looks_plain(cells):
                return "plain"  # (a near miss gets read_plain_csv's precise header error)
        if cells[0].lower() == "trajectories" and not any(cells[1:]):
            return "vicon"
    if first is None:
        raise _fail(path, "is empty")
    raise _fail(
        path,
        "is not a recognised recording: expected a Vicon Nexus export (a 'TRAJECTORIES' line), "
        "an Objects export (first line 'Objects') or a plain CSV with header 't,x,y,z' or 'x,y,z'",
    )


def _kind(path) -> str:
    p = Path(path)
    suffix = p.suffix.lower()
    if p.is_dir():
        raise _fail(path, "is a folder, not a recording (use read_folder)")
    if suffix not in SUPPORTED_SUFFIXES:
        raise _fail(path, f"unsupported file type {suffix or '(no extension)'!r}; expected {', '.join(SUPPORTED_SUFFIXES)}")
    if not p.exists():
        raise _fail(path, "no such file")
    if suffix == ".csv":
        return _csv_kind(path)
    return suffix[1:]


@_guard
def read_recording(
    path: str | Path, marker: str | None = None, unit: str | None = None, rate: float | None = None
) -> Trajectory:
    """Read one trajectory from any supported file.

    The layout comes from the extension (``.c3d``, ``.npz``) or, for ``.csv``, from the
    first lines: a ``TRAJECTORIES`` line -> Vicon Nexus, first line ``Objects`` ->
    Objects export, header ``t,x,y,z`` / ``x,y,z`` -> plain CSV.

    Parameters
    ----------
    marker : str, optional
        Marker / object name for files that hold several (ignored for plain CSV and NPZ).
    unit : {"mm", "cm", "m"}, optional
        Unit for files that do not state one (plain CSV, Vicon CSV without units row,
        NPZ without ``unit`` key, C3D with empty POINT:UNITS).
    rate : float, optional
        Rate (Hz) for files that do not state one (``x,y,z`` CSV, NPZ without ``rate``).
    """
    kind = _kind(path)
    if kind == "vicon":
        return read_vicon_csv(path, marker, unit=unit)
    if kind == "objects":
        return read_objects_csv(path, marker, unit=unit)
    if kind == "plain":
        return read_plain_csv(path, unit=unit, rate=rate)
    if kind == "c3d":
        return read_c3d(path, marker, unit=unit)
    return read_npz(path, rate=rate, unit=unit)


@_guard
def list_markers(path: str | Path) -> list[str]:
    """Names of the markers (Vicon, C3D) or objects (Objects export) in a file, in file
    order; ``[]`` for plain CSV and NPZ, which hold one unnamed trajectory."""
    kind = _kind(path)
    if kind == "vicon":
        return list(_vicon_table(path).names)
    if kind == "objects":
        return list(_objects_table(path).names)
    if kind == "c3d":
        _, _, labels = _open_c3d(path)
        _check_duplicates(str(path), labels)
        return labels
    return []


def read_folder(
    path: str | Path,
    marker: str | None = None,
    unit: str | None = None,
    rate: float | None = None,
    pattern: str = "*",
) -> list[Trajectory]:
    """Read every supported recording of a folder, in sorted path order.

    Files matching ``pattern`` (``Path.glob``; ``"**/*"`` recurses) whose extension is
    one of :data:`SUPPORTED_SUFFIXES` are read with :func:`read_recording`; hidden files
    are skipped. The first bad file stops the read with its RecordingError.
    """
    folder = Path(path)
    if not folder.is_dir():
        raise _fail(path, "no such folder" if not folder.exists() else "is not a folder")
    try:
        files = sorted(
            p for p in folder.glob(pattern)
            if p.is_file() and p.suffix.lower() in SUPPORTED_SUFFIXES and not p.name.startswith(".")
        )
    except (ValueError, OSError) as exc:
        raise _fail(path, f"cannot list files matching {pattern!r} ({exc})") from exc
    if not files:
        raise _fail(path, f"no recordings matching {pattern!r} ({', '.join(SUPPORTED_SUFFIXES)})")
    return [read_recording(p, marker=marker, unit=unit, rate=rate) for p in files]
