"""Readers of recordings (phase_rl/data/recordings.py): sample files, round trips, bad input."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from phase_rl.data.recordings import (
    MAX_ABS_POSITION_M,
    check_scale,
    extent,
    list_markers,
    parse_name,
    read_c3d,
    read_folder,
    read_npz,
    read_objects_csv,
    read_plain_csv,
    read_recording,
    read_vicon_csv,
)
from phase_rl.data.trajectory import Trajectory
from phase_rl.errors import PhaseRLError, RecordingError

SAMPLES = Path(__file__).resolve().parent / "data"  # copies of the shared motion-capture samples
NEXUS = SAMPLES / "vicon_nexus_trajectories.csv"
OBJECTS = SAMPLES / "objects_export.csv"

MARKERS = ("SHO1", "HAN1", "HAN2")


# --------------------------------------------------------------------------- builders


def mm_values(n: int, n_markers: int = 3, seed: int = 0) -> np.ndarray:
    """``[n, n_markers, 3]`` plausible positions in mm, rounded as the CSV writes them."""
    rng = np.random.default_rng(seed)
    values = rng.uniform(-2000.0, 2000.0, size=(n, n_markers, 3))
    return np.round(values, 6)


def nexus_lines(
    values: np.ndarray,
    names=MARKERS,
    units: str | None = None,
    analog: bool = True,
    frames=None,
    blank=(),
) -> list[str]:
    """A Vicon Nexus trajectory export as a list of lines (no newlines).

    ``blank`` lists ``(row, marker index)`` cells to leave empty (occlusions).
    """
    n = len(values)
    frames = list(range(1, n + 1)) if frames is None else list(frames)
    lines = ["Trial01", "Date:,2023/11/20", 'Description:,""', "", "TRAJECTORIES", "100.000000,Hz"]
    lines.append("," + ",".join(f"{name},," for name in names))
    lines.append("Field #," + ",".join("X,Y,Z" for _ in names))
    if units is not None:
        lines.append("," + ",".join(f"{units},{units},{units}" for _ in names))
    for i in range(n):
        cells = [str(frames[i])]
        for m in range(len(names)):
            if (i, m) in blank:
                cells += ["", "", ""]
            else:
                cells += [f"{v:.6f}" for v in values[i, m]]
        lines.append(",".join(cells))
    if analog:
        lines += ["", "ANALOG", "1000.000000,Hz", "Sample #,Digitimer", "Units:,V", "1,0.000056", "2,-0.000187"]
    return lines


def first_data_line(lines: list[str]) -> int:
    """1-based line number of the first frame row of ``nexus_lines`` output."""
    field = next(i for i, line in enumerate(lines) if line.startswith("Field #"))
    has_units = lines[field + 1].startswith(",")
    return field + (2 if has_units else 1) + 1


def objects_lines(values: np.ndarray, names=("Global Angle belly:belly", "Global Angle right_hand:right_hand")) -> list[str]:
    lines = ["\ufeffObjects", "100"]
    lines.append(",," + ",".join(f"{name},,,,," for name in names))
    lines.append("Frame,Sub Frame," + ",".join("RX,RY,RZ,TX,TY,TZ" for _ in names))
    lines.append(",," + ",".join("rad,rad,rad,mm,mm,mm" for _ in names))
    for i in range(len(values)):
        cells = [str(i + 1), "0"]
        for m in range(len(names)):
            cells += ["0.010000", "-0.020000", "0.030000"] + [f"{v:.6f}" for v in values[i, m]]
        lines.append(",".join(cells))
    return lines


def plain_lines(values_mm: np.ndarray, with_t: bool = True, rate: float = 100.0) -> list[str]:
    lines = ["t,x,y,z" if with_t else "x,y,z"]
    for i, row in enumerate(values_mm):
        cells = ([f"{i / rate:.6f}"] if with_t else []) + [f"{v:.6f}" for v in row]
        lines.append(",".join(cells))
    return lines


def write(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def assert_error(exc_info, path: Path, *fragments: str) -> str:
    """The error is a one-line RecordingError that names the file and each fragment."""
    assert exc_info.type is RecordingError
    message = str(exc_info.value)
    assert "\n" not in message
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    return message


# --------------------------------------------------------------------------- sample files


def test_nexus_sample_shape_rate_metres():
    traj = read_vicon_csv(NEXUS, "HAN1")
    assert isinstance(traj, Trajectory)
    assert traj.positions.shape == (600, 3)
    assert traj.rate == 100.0
    np.testing.assert_allclose(traj.positions[0], [-0.293857716, 0.699140293, 1.588770853], rtol=0, atol=1e-12)
    assert traj.valid.all()
    assert traj.source == str(NEXUS) and traj.marker == "HAN1"
    assert traj.extra["unit"] == "mm" and traj.extra["first_frame"] == 1
    assert list_markers(NEXUS) == ["SHO1", "HAN1", "HAN2"]


def test_nexus_sample_han2_gap_is_nan_and_finite_around():
    traj = read_recording(NEXUS, marker="HAN2")
    gap = np.flatnonzero(~traj.valid)
    # Frames 251-262 of HAN2 are blank cells in the file (rows 250-261).
    np.testing.assert_array_equal(gap, np.arange(250, 262))
    assert np.isnan(traj.positions[gap]).all()
    assert np.isfinite(traj.positions[249]).all() and np.isfinite(traj.positions[262]).all()
    # The other markers are seen during HAN2's gap.
    assert read_recording(NEXUS, marker="HAN1").valid[gap].all()


def test_nexus_sample_analog_section_not_read(tmp_path):
    traj = read_vicon_csv(NEXUS, "HAN2")
    assert len(traj) == 600  # the ANALOG rows (1000 Hz, 1 column) would add many more
    np.testing.assert_allclose(traj.positions[-1], [0.218317622, 1.060786079, 1.534553965], rtol=0, atol=1e-12)
    lines = NEXUS.read_text(encoding="utf-8").splitlines()
    cut = write(tmp_path / "no_analog.csv", lines[: lines.index("ANALOG") - 1])
    np.testing.assert_array_equal(read_vicon_csv(cut, "HAN2").positions, traj.positions)


def test_objects_sample_right_hand_equals_nexus_han1():
    hand = read_objects_csv(OBJECTS, "right_hand")
    assert hand.positions.shape == (600, 3) and hand.rate == 100.0
    assert hand.marker == "Global Angle right_hand:right_hand"
    np.testing.assert_allclose(hand.positions[0], [-0.293857716, 0.699140293, 1.588770853], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(hand.positions, read_vicon_csv(NEXUS, "HAN1").positions)
    np.testing.assert_array_equal(read_recording(OBJECTS, "belly").positions, read_vicon_csv(NEXUS, "SHO1").positions)
    assert list_markers(OBJECTS) == ["Global Angle belly:belly", "Global Angle right_hand:right_hand"]


def test_objects_name_matching_full_colon_and_last_word():
    full = read_objects_csv(OBJECTS, "Global Angle right_hand:right_hand").positions
    for name in ("right_hand", "Global Angle right_hand:right_hand"):
        np.testing.assert_array_equal(read_objects_csv(OBJECTS, name).positions, full)
    with pytest.raises(PhaseRLError) as info:
        read_objects_csv(OBJECTS, "left_hand")
    assert_error(info, OBJECTS, "no object 'left_hand'", "Global Angle belly:belly", "Global Angle right_hand:right_hand")


def test_sniffing_picks_the_right_reader_for_the_samples():
    assert read_recording(NEXUS, "HAN1").extra["format"] == "vicon"
    assert read_recording(OBJECTS, "right_hand").extra["format"] == "objects"


# --------------------------------------------------------------------------- Vicon variants


def test_vicon_subject_prefix_accepts_bare_and_full_name(tmp_path):
    values = mm_values(5)
    path = write(tmp_path / "s.csv", nexus_lines(values, names=("Subject:SHO1", "Subject:HAN1", "Subject:HAN2")))
    bare = read_vicon_csv(path, "HAN1")
    full = read_vicon_csv(path, "Subject:HAN1")
    np.testing.assert_allclose(bare.positions, values[:, 1] / 1000, rtol=1e-12)
    np.testing.assert_array_equal(full.positions, bare.positions)
    assert bare.marker == "Subject:HAN1"


def test_vicon_ambiguous_bare_name(tmp_path):
    path = write(tmp_path / "two.csv", nexus_lines(mm_values(4, 2), names=("A:HAN1", "B:HAN1")))
    with pytest.raises(RecordingError) as info:
        read_vicon_csv(path, "HAN1")
    assert_error(info, path, "ambiguous", "A:HAN1", "B:HAN1")
    np.testing.assert_allclose(read_vicon_csv(path, "B:HAN1").positions, mm_values(4, 2)[:, 1] / 1000, rtol=1e-12)


@pytest.mark.parametrize(("unit", "scale"), [("mm", 1e-3), ("cm", 1e-2), ("m", 1.0)])
def test_vicon_units_row_is_used(tmp_path, unit, scale):
    values = mm_values(4)
    path = write(tmp_path / "u.csv", nexus_lines(values, units=unit))
    traj = read_vicon_csv(path, "HAN2")
    np.testing.assert_allclose(traj.positions, values[:, 2] * scale, rtol=1e-15)
    assert traj.extra["unit"] == unit


def test_vicon_without_units_row_uses_unit_argument_else_mm(tmp_path):
    values = mm_values(4)
    path = write(tmp_path / "nounits.csv", nexus_lines(values))
    np.testing.assert_allclose(read_vicon_csv(path, "HAN1").positions, values[:, 1] / 1000, rtol=1e-12)
    np.testing.assert_array_equal(read_recording(path, "HAN1", unit="m").positions, values[:, 1])
    # A units row wins over unit=.
    stated = write(tmp_path / "stated.csv", nexus_lines(values, units="mm"))
    np.testing.assert_allclose(read_recording(stated, "HAN1", unit="m").positions, values[:, 1] / 1000, rtol=1e-12)


def test_vicon_missing_frames_become_nan_rows(tmp_path):
    values = mm_values(4)
    path = write(tmp_path / "holes.csv", nexus_lines(values, frames=[10, 11, 14, 15]))
    traj = read_vicon_csv(path, "SHO1")
    assert len(traj) == 6 and traj.extra["first_frame"] == 10
    np.testing.assert_array_equal(traj.valid, [True, True, False, False, True, True])
    np.testing.assert_allclose(traj.positions[[0, 1, 4, 5]], values[:, 0] / 1000, rtol=1e-12)


def test_vicon_partly_blank_sample_is_occluded(tmp_path):
    values = mm_values(4)
    lines = nexus_lines(values)
    row = first_data_line(lines) + 1  # second frame
    cells = lines[row - 1].split(",")
    cells[5] = ""  # HAN1 Y only
    lines[row - 1] = ",".join(cells)
    traj = read_vicon_csv(write(tmp_path / "part.csv", lines), "HAN1")
    np.testing.assert_array_equal(traj.valid, [True, False, True, True])


def test_vicon_nexus2_sub_frame_layout(tmp_path):
    values = mm_values(3, 2)
    lines = ["Trajectories", "100", ",,Sub:HAN1,,,Sub:HAN2,,", "Frame,Sub Frame,X,Y,Z,X,Y,Z", ",,mm,mm,mm,mm,mm,mm"]
    for i in range(3):
        lines.append(",".join([str(i + 1), "0"] + [f"{v:.6f}" for v in values[i].ravel()]))
    path = write(tmp_path / "nexus2.csv", lines)
    np.testing.assert_allclose(read_recording(path, "HAN2").positions, values[:, 1] / 1000, rtol=1e-12)


def test_single_marker_needs_no_marker_argument(tmp_path):
    values = mm_values(4, 1)
    path = write(tmp_path / "one.csv", nexus_lines(values, names=("HAN1",)))
    traj = read_recording(path)
    assert traj.marker == "HAN1"
    np.testing.assert_allclose(traj.positions, values[:, 0] / 1000, rtol=1e-12)


# --------------------------------------------------------------------------- C3D


def make_c3d(path: Path, labels=("SHO1", "HAN1"), units="mm", rate=200.0, n=6) -> np.ndarray:
    """Write a C3D with ezc3d; HAN1 frame 2 has residual -1, frame 4 is all zeros."""
    ezc3d = pytest.importorskip("ezc3d")
    c3d = ezc3d.c3d()
    c3d["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c3d["parameters"]["POINT"]["LABELS"]["value"] = tuple(labels)
    c3d.add_parameter("POINT", "UNITS", units)
    xyz = np.arange(3 * len(labels) * n, dtype=np.float64).reshape(3, len(labels), n) + 100.0
    xyz[:, 1, 4] = 0.0
    points = np.ones((4, len(labels), n))
    points[:3] = xyz
    residuals = np.zeros((1, len(labels), n))
    residuals[0, 1, 2] = -1.0
    c3d["data"]["points"] = points
    c3d["data"]["meta_points"]["residuals"] = residuals
    c3d.write(str(path))
    return xyz


def test_c3d_round_trip(tmp_path):
    path = tmp_path / "g2_p3_blinded_t4.c3d"
    xyz = make_c3d(path)
    traj = read_c3d(path, "HAN1")
    assert traj.positions.shape == (6, 3) and traj.rate == 200.0 and traj.marker == "HAN1"
    np.testing.assert_array_equal(traj.valid, [True, True, False, True, False, True])
    np.testing.assert_allclose(traj.positions[traj.valid], xyz[:, 1, traj.valid].T / 1000, rtol=1e-6)
    assert (traj.group, traj.participant, traj.condition, traj.trial) == (2, 3, "blinded", 4)
    assert list_markers(path) == ["SHO1", "HAN1"]
    np.testing.assert_array_equal(read_recording(path, "SHO1").positions, read_c3d(path, "SHO1").positions)


def test_c3d_units_in_metres(tmp_path):
    path = tmp_path / "m.c3d"
    xyz = make_c3d(path, units="m")
    np.testing.assert_allclose(read_c3d(path, "SHO1").positions, xyz[:, 0].T, rtol=1e-6)


def test_c3d_missing_marker_and_bad_file(tmp_path):
    path = tmp_path / "x.c3d"
    make_c3d(path)
    with pytest.raises(RecordingError) as info:
        read_c3d(path, "HAN9")
    assert_error(info, path, "no marker 'HAN9'", "SHO1, HAN1")
    with pytest.raises(RecordingError) as info:
        read_c3d(path)
    assert_error(info, path, "marker=", "SHO1, HAN1")
    junk = tmp_path / "junk.c3d"
    junk.write_bytes(b"this is not a c3d file at all" * 10)
    with pytest.raises(RecordingError) as info:
        read_recording(junk, "HAN1")
    assert_error(info, junk, "not a readable C3D file")


def test_c3d_without_ezc3d_says_how_to_install(tmp_path, monkeypatch):
    path = tmp_path / "a.c3d"
    path.write_bytes(b"\x00" * 512)
    monkeypatch.setitem(sys.modules, "ezc3d", None)  # makes `import ezc3d` raise ImportError
    with pytest.raises(RecordingError) as info:
        read_c3d(path, "HAN1")
    assert_error(info, path, "pip install phase_rl[c3d]")


# --------------------------------------------------------------------------- plain CSV and NPZ


def test_plain_csv_t_xyz_in_mm(tmp_path):
    values = mm_values(50, 1)[:, 0]
    path = write(tmp_path / "plain.csv", plain_lines(values, rate=250.0))
    traj = read_plain_csv(path)
    assert traj.positions.shape == (50, 3)
    assert traj.rate == pytest.approx(250.0, rel=1e-6)
    np.testing.assert_allclose(traj.positions, values / 1000, rtol=1e-12)
    np.testing.assert_array_equal(read_recording(path).positions, traj.positions)


def test_plain_csv_unit_m_and_xyz_with_rate(tmp_path):
    values = np.round(np.random.default_rng(1).uniform(-1, 1, (20, 3)), 6)
    path = write(tmp_path / "metres.csv", plain_lines(values, with_t=False))
    traj = read_recording(path, unit="m", rate=60.0)
    np.testing.assert_array_equal(traj.positions, values)
    assert traj.rate == 60.0
    np.testing.assert_allclose(read_plain_csv(path, unit="cm", rate=60).positions, values / 100, rtol=1e-15)


def test_plain_csv_blank_cells_are_occluded(tmp_path):
    path = write(tmp_path / "gaps.csv", ["t,x,y,z", "0,1,2,3", "0.01,,,", "0.02,4,nan,6", "0.03,7,8,9"])
    traj = read_plain_csv(path)
    np.testing.assert_array_equal(traj.valid, [True, False, False, True])
    np.testing.assert_allclose(traj.positions[3], [0.007, 0.008, 0.009], rtol=1e-12)


def test_npz_metres_and_unit_key(tmp_path):
    positions = np.random.default_rng(2).normal(size=(30, 3))
    positions[5] = np.nan
    np.savez(tmp_path / "a.npz", positions=positions, rate=120.0)
    traj = read_npz(tmp_path / "a.npz")
    np.testing.assert_array_equal(traj.positions, positions)
    assert traj.rate == 120.0 and not traj.valid[5]
    np.savez(tmp_path / "b.npz", positions=positions * 1000, unit="mm")
    traj = read_recording(tmp_path / "b.npz", rate=50)
    np.testing.assert_allclose(traj.positions, positions, rtol=1e-12)
    assert traj.rate == 50.0


def test_npz_bad_contents(tmp_path):
    np.savez(tmp_path / "nopos.npz", x=np.zeros((3, 3)), rate=100)
    with pytest.raises(RecordingError) as info:
        read_npz(tmp_path / "nopos.npz")
    assert_error(info, tmp_path / "nopos.npz", "no 'positions'")
    np.savez(tmp_path / "norate.npz", positions=np.zeros((3, 3)) + 1)
    with pytest.raises(RecordingError) as info:
        read_recording(tmp_path / "norate.npz")
    assert_error(info, tmp_path / "norate.npz", "rate=")
    np.savez(tmp_path / "shape.npz", positions=np.zeros((3, 2)), rate=100)
    with pytest.raises(RecordingError) as info:
        read_npz(tmp_path / "shape.npz")
    assert_error(info, tmp_path / "shape.npz", "[T, 3]")
    np.savez(tmp_path / "huge.npz", positions=np.full((3, 3), 1e10), unit="mm", rate=100)
    with pytest.raises(RecordingError) as info:
        read_npz(tmp_path / "huge.npz")
    assert_error(info, tmp_path / "huge.npz", "not a plausible position")
    np.save(tmp_path / "single.npy", np.zeros((3, 3)))
    (tmp_path / "single.npy").rename(tmp_path / "single.npz")
    with pytest.raises(RecordingError) as info:
        read_npz(tmp_path / "single.npz", rate=10)
    assert_error(info, tmp_path / "single.npz", "single .npy array")
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"PK\x03\x04 broken zip")
    with pytest.raises(RecordingError) as info:
        read_recording(garbage)
    assert_error(info, garbage, "not a readable .npz")


def test_npz_that_is_not_an_archive_never_suggests_pickle(tmp_path):
    """numpy's own message for a file it cannot read suggests allow_pickle=, unsafe on any file."""
    for name, content in [("text.npz", b"positions,rate\n1,2\n"), ("empty.npz", b"")]:
        (tmp_path / name).write_bytes(content)
        with pytest.raises(RecordingError) as info:
            read_recording(tmp_path / name, rate=100)
        message = assert_error(info, tmp_path / name, "not an .npz file")
        assert "pickle" not in message
    np.savez(tmp_path / "objects.npz", positions=np.array([[1, 2, 3]], dtype=object), rate=100.0)
    with pytest.raises(RecordingError) as info:
        read_npz(tmp_path / "objects.npz")
    assert "allow_pickle" not in assert_error(info, tmp_path / "objects.npz", "Python objects")


def test_a_directory_is_not_an_unsupported_file_type(tmp_path):
    folder = tmp_path / "session"
    folder.mkdir()
    with pytest.raises(RecordingError) as info:
        read_recording(folder)
    assert "unsupported file type" not in assert_error(info, folder, "is a folder")


def test_where_the_unit_came_from(tmp_path):
    values = mm_values(20)
    stated = read_vicon_csv(write(tmp_path / "u.csv", nexus_lines(values, units="mm")), "HAN1", unit="m")
    assert stated.extra["unit"] == "mm" and stated.extra["unit_from"] == "file"
    assert read_vicon_csv(write(tmp_path / "n.csv", nexus_lines(values)), "HAN1").extra["unit_from"] == "default"
    np.savez(tmp_path / "a.npz", positions=values[:, 0], rate=100.0)
    assert read_npz(tmp_path / "a.npz").extra == {"format": "npz", "unit": "m", "unit_from": "default"}
    assert read_npz(tmp_path / "a.npz", unit="mm").extra["unit_from"] == "unit="
    plain = write(tmp_path / "p.csv", ["x,y,z", "1,2,3", "4,5,6"])
    assert read_plain_csv(plain, rate=100).extra["unit_from"] == "default"


def _swing(seconds: float = 4.0, rate: float = 100.0, amplitude_m: float = 0.15) -> np.ndarray:
    t = np.arange(int(seconds * rate)) / rate
    return np.stack([amplitude_m * np.cos(2 * np.pi * t), 0.02 * np.sin(2 * np.pi * t), 1.0 + 0 * t], 1)


def test_scale_that_does_not_fit_the_unit_is_refused_naming_unit(tmp_path):
    np.savez(tmp_path / "mm.npz", positions=_swing() * 1000, rate=100.0)  # mm, no unit key: read as metres
    with pytest.raises(RecordingError) as info:
        check_scale(read_npz(tmp_path / "mm.npz"))
    assert_error(info, tmp_path / "mm.npz", "over 10 m", "NPZ default", "pass unit=mm")
    plain = write(tmp_path / "m.csv", ["x,y,z", *(f"{x:.6f},{y:.6f},{z:.6f}" for x, y, z in _swing())])  # metres read as mm
    with pytest.raises(RecordingError) as info:
        check_scale(read_plain_csv(plain, rate=100))
    assert_error(info, plain, "under 1 mm", "pass unit=m")
    fine = read_npz(tmp_path / "mm.npz", unit="mm")
    assert check_scale(fine) is fine and extent(fine.positions) == pytest.approx(0.3, rel=0.01)
    spiked = _swing()
    spiked[7] = [400.0, 0.0, 1.0]  # one corrupt sample does not make the movement 400 m wide
    np.savez(tmp_path / "spike.npz", positions=spiked, rate=100.0)
    check_scale(read_npz(tmp_path / "spike.npz"))


# --------------------------------------------------------------------------- folders and names


def test_read_folder_reads_every_supported_file_sorted(tmp_path):
    values = mm_values(8)
    write(tmp_path / "g1_p2_coupled_t3.csv", nexus_lines(values))
    write(tmp_path / "g1_p1_blinded_t1.csv", plain_lines(values[:, 1], rate=100.0))
    np.savez(tmp_path / "g2_p1_coupled_t2.npz", positions=values[:, 1] / 1000, rate=100.0)
    (tmp_path / "README.txt").write_text("not a recording")
    (tmp_path / ".hidden.csv").write_text("junk")
    trajs = read_folder(tmp_path, marker="HAN1")
    assert [Path(t.source).name for t in trajs] == ["g1_p1_blinded_t1.csv", "g1_p2_coupled_t3.csv", "g2_p1_coupled_t2.npz"]
    assert [t.name for t in trajs] == ["g1_p1_blinded_t1", "g1_p2_coupled_t3", "g2_p1_coupled_t2"]
    for traj in trajs:
        np.testing.assert_allclose(traj.positions, values[:, 1] / 1000, rtol=1e-15)
    assert [t.source for t in read_folder(tmp_path, marker="HAN1", pattern="*.npz")] == [str(tmp_path / "g2_p1_coupled_t2.npz")]


def test_read_folder_includes_c3d(tmp_path):
    xyz = make_c3d(tmp_path / "b.c3d")
    write(tmp_path / "a.csv", plain_lines(mm_values(6, 1)[:, 0]))
    trajs = read_folder(tmp_path, marker="HAN1")  # marker= is ignored by the plain CSV
    assert [t.extra["format"] for t in trajs] == ["plain", "c3d"]
    np.testing.assert_allclose(trajs[1].positions[0], xyz[:, 1, 0] / 1000, rtol=1e-6)


def test_read_folder_errors(tmp_path):
    with pytest.raises(RecordingError) as info:
        read_folder(tmp_path)
    assert_error(info, tmp_path, "no recordings")
    with pytest.raises(RecordingError) as info:
        read_folder(tmp_path / "nowhere")
    assert_error(info, tmp_path / "nowhere", "no such folder")
    write(tmp_path / "multi.csv", nexus_lines(mm_values(4)))
    with pytest.raises(RecordingError) as info:
        read_folder(tmp_path)
    assert_error(info, tmp_path / "multi.csv", "marker=")


def test_parse_name():
    assert parse_name("/x/g1_p2_coupled_t3.csv") == {"group": 1, "participant": 2, "condition": "coupled", "trial": 3}
    assert parse_name("g10_p4_free_walk_t12_raw.c3d") == {"group": 10, "participant": 4, "condition": "free_walk", "trial": 12}
    assert parse_name("Trial01.csv") == {}


# --------------------------------------------------------------------------- bad input


@pytest.fixture
def vicon(tmp_path):
    """A valid 6-frame Nexus file named vicon.csv; returns (path, lines, values)."""
    values = mm_values(6)
    lines = nexus_lines(values)
    return tmp_path / "vicon.csv", lines, values


def test_bad_missing_marker_lists_markers(vicon):
    path, lines, _ = vicon
    write(path, lines)
    with pytest.raises(RecordingError) as info:
        read_recording(path, marker="HAN9")
    assert str(info.value) == f"{path}: no marker 'HAN9'; markers: SHO1, HAN1, HAN2"


def test_bad_no_marker_with_several(vicon):
    path, lines, _ = vicon
    write(path, lines)
    with pytest.raises(RecordingError) as info:
        read_recording(path)
    assert_error(info, path, "marker=", "SHO1, HAN1, HAN2")


def test_bad_non_numeric_cell_names_line_and_column(vicon):
    path, lines, _ = vicon
    line = first_data_line(lines) + 2
    cells = lines[line - 1].split(",")
    cells[4] = "abc"  # HAN1 X
    lines[line - 1] = ",".join(cells)
    write(path, lines)
    with pytest.raises(RecordingError) as info:
        read_recording(path, "HAN1")
    assert str(info.value) == f"{path}:{line}: column 5: 'abc' is not a number"


def test_bad_frame_number(vicon):
    path, lines, _ = vicon
    line = first_data_line(lines)
    lines[line - 1] = "one" + lines[line - 1][1:]
    write(path, lines)
    with pytest.raises(RecordingError) as info:
        read_recording(path, "HAN1")
    assert str(info.value) == f"{path}:{line}: column 1: 'one' is not a frame number"


def test_bad_frames_not_increasing(vicon):
    path, lines, values = vicon
    write(path, nexus_lines(values, frames=[1, 2, 3, 3, 4, 5]))
    with pytest.raises(RecordingError) as info:
        read_recording(path, "HAN1")
    assert_error(info, path, f":{first_data_line(lines) + 3}:", "frame 3 after frame 3")


def test_bad_other_layout(tmp_path):
    plain = write(tmp_path / "plain.csv", plain_lines(mm_values(5, 1)[:, 0]))
    with pytest.raises(RecordingError) as info:
        read_vicon_csv(plain, "HAN1")
    assert_error(info, plain, "expected a Vicon Nexus trajectory export", "TRAJECTORIES")
    with pytest.raises(RecordingError) as info:
        read_objects_csv(plain, "right_hand")
    assert_error(info, plain, "expected a Vicon Objects export")
    other = write(tmp_path / "other.csv", ["a,b,c", "1,2,3"])
    with pytest.raises(RecordingError) as info:
        read_recording(other)
    assert_error(info, other, "not a recognised recording", "TRAJECTORIES", "Objects", "t,x,y,z")
    with pytest.raises(RecordingError) as info:
        read_plain_csv(other)
    assert_error(info, other, ":1:", "'a,b,c' is not 't,x,y,z' or 'x,y,z'")
    odd = tmp_path / "data.xlsx"
    odd.write_bytes(b"PK")
    with pytest.raises(RecordingError) as info:
        read_recording(odd)
    assert_error(info, odd, "unsupported file type '.xlsx'")
    with pytest.raises(RecordingError) as info:
        read_recording(tmp_path / "absent.csv")
    assert_error(info, tmp_path / "absent.csv", "no such file")


def test_bad_truncated_row(vicon):
    path, lines, _ = vicon
    line = first_data_line(lines) + 3
    lines[line - 1] = lines[line - 1][:25]
    write(path, lines)
    with pytest.raises(RecordingError) as info:
        read_recording(path, "HAN1")
    assert_error(info, path, f":{line}:", "truncated")


def test_bad_truncated_file(vicon):
    path, lines, _ = vicon
    text = "\n".join(lines[: first_data_line(lines) + 2])
    path.write_text(text[:-30], encoding="utf-8")  # cut inside the last frame row, no newline
    with pytest.raises(RecordingError) as info:
        read_recording(path, "HAN1")
    assert_error(info, path, f":{first_data_line(lines) + 2}:", "truncated")


@pytest.mark.parametrize(
    ("header", "expected"),
    [
        ("Foo,X,Y,Z,X,Y,Z,X,Y,Z", "expected the 'Field #,X,Y,Z,...' row"),
        ("Field #,X,Y,Z,X,Y,Q,X,Y,Z", "under marker 'HAN1' are 'X,Y,Q', expected X,Y,Z"),
    ],
)
def test_bad_wrong_header(vicon, header, expected):
    path, lines, _ = vicon
    index = next(i for i, line in enumerate(lines) if line.startswith("Field #"))
    lines[index] = header
    write(path, lines)
    with pytest.raises(RecordingError) as info:
        read_recording(path, "HAN1")
    assert_error(info, path, f":{index + 1}:", expected)


def test_bad_missing_marker_row(vicon):
    path, lines, _ = vicon
    lines.pop(next(i for i, line in enumerate(lines) if line.startswith(",SHO1")))
    write(path, lines)
    with pytest.raises(RecordingError) as info:
        read_vicon_csv(path, "HAN1")
    assert_error(info, path, "expected the marker-name row")


def test_bad_unknown_unit_in_units_row(tmp_path):
    path = write(tmp_path / "inch.csv", nexus_lines(mm_values(3), units="in"))
    with pytest.raises(RecordingError) as info:
        read_vicon_csv(path, "HAN1")
    assert_error(info, path, ":9: column 5", "unit 'in' is not one of m, cm, mm")


@pytest.mark.parametrize("reader", [read_recording, read_vicon_csv, read_objects_csv, read_plain_csv])
@pytest.mark.parametrize("content", ["", "\n\n  \n"])
def test_bad_empty_file(tmp_path, reader, content):
    path = tmp_path / "empty.csv"
    path.write_text(content)
    with pytest.raises(RecordingError) as info:
        reader(path)
    assert_error(info, path, "is empty")


def test_bad_header_only_no_frames(vicon):
    path, lines, _ = vicon
    write(path, lines[: first_data_line(lines) - 1])
    with pytest.raises(RecordingError) as info:
        read_recording(path, "HAN1")
    assert_error(info, path, "HAN1 is empty")


def test_bad_duplicated_marker_names(vicon, tmp_path):
    path, _, values = vicon
    write(path, nexus_lines(values, names=("SHO1", "HAN1", "HAN1")))
    with pytest.raises(RecordingError) as info:
        read_recording(path, "SHO1")
    assert_error(info, path, "'HAN1' appears twice")
    with pytest.raises(RecordingError):
        list_markers(path)
    objects = write(tmp_path / "objects.csv", objects_lines(mm_values(3, 2), names=("a:a", "a:a")))
    with pytest.raises(RecordingError) as info:
        read_recording(objects, "a")
    assert_error(info, objects, "object name 'a:a' appears twice")


@pytest.mark.parametrize("huge", ["1e10", "-4e12", "inf", "-inf", "1e400"])
def test_bad_huge_values(vicon, huge):
    path, lines, _ = vicon
    line = first_data_line(lines) + 1
    cells = lines[line - 1].split(",")
    cells[6] = huge  # HAN1 Z
    lines[line - 1] = ",".join(cells)
    write(path, lines)
    with pytest.raises(RecordingError) as info:
        read_recording(path, "HAN1")
    assert_error(info, path, f":{line}: column 7", "not a plausible position")
    # The same value in another marker's column does not stop reading HAN1.
    assert len(read_recording(path, "HAN2")) == 6


def test_huge_limit_is_after_unit_conversion(tmp_path):
    ok = write(tmp_path / "ok.csv", ["x,y,z", "9e8,0,0", "0,0,0"])  # 9e5 m in mm
    assert read_plain_csv(ok, rate=10).positions[0, 0] == pytest.approx(9e5)
    with pytest.raises(RecordingError) as info:
        read_plain_csv(ok, unit="m", rate=10)
    assert_error(info, ok, ":2: column 1", f"|x| > {MAX_ABS_POSITION_M:g} m")


def test_bad_all_gap_trajectory(vicon):
    path, _, values = vicon
    write(path, nexus_lines(values, blank={(i, 1) for i in range(len(values))}))
    with pytest.raises(RecordingError) as info:
        read_recording(path, "HAN1")
    assert_error(info, path, "HAN1 has 0 valid samples of 6")


def test_bad_not_utf8(vicon):
    path, lines, _ = vicon
    path.write_bytes("\n".join(lines[:3]).encode() + b"\n\xff\xfe\x00garbage\n")
    with pytest.raises(RecordingError) as info:
        read_recording(path, "HAN1")
    assert_error(info, path, "not UTF-8")


def test_bad_plain_csv_inputs(tmp_path):
    jitter = write(tmp_path / "jitter.csv", ["t,x,y,z", "0,1,1,1", "0.01,1,1,1", "0.025,1,1,1", "0.035,1,1,1"])
    with pytest.raises(RecordingError) as info:
        read_plain_csv(jitter)
    assert_error(info, jitter, ":4:", "uniform within 1 %")
    back = write(tmp_path / "back.csv", ["t,x,y,z", "0,1,1,1", "0.01,1,1,1", "0.0,1,1,1"])
    with pytest.raises(RecordingError) as info:
        read_plain_csv(back)
    assert_error(info, back, ":4:", "must increase")
    norate = write(tmp_path / "norate.csv", ["x,y,z", "1,1,1", "2,2,2"])
    with pytest.raises(RecordingError) as info:
        read_recording(norate)
    assert_error(info, norate, "rate=")
    with pytest.raises(RecordingError) as info:
        read_plain_csv(norate, unit="inch", rate=10)
    assert_error(info, norate, "unit 'inch' is not one of m, cm, mm")
    hole = write(tmp_path / "hole.csv", ["x,y,z", "1,1,1", "", "2,2,2"])
    with pytest.raises(RecordingError) as info:
        read_plain_csv(hole, rate=10)
    assert_error(info, hole, ":3:", "blank line inside the data")
    text = write(tmp_path / "text.csv", ["t,x,y,z", "0,1,1,1", "0.01,1,zz,1"])
    with pytest.raises(RecordingError) as info:
        read_plain_csv(text)
    assert str(info.value) == f"{text}:3: column 3: 'zz' is not a number"


# --------------------------------------------------------------------------- property test

_TEXT = st.text(
    alphabet=st.characters(exclude_characters="\r\n\x00", exclude_categories=("Cs",)),
    min_size=0,
    max_size=12,
)
_HUGE = st.sampled_from(["1e300", "-1e300", "inf", "-inf", "1e10", "1e400", "NaN"])


@st.composite
def mutated_files(draw):
    """A valid Vicon or plain CSV text and one mutation of it.

    Returns ``(kind, lines, data_lines, expected_m, mutated_line, must_fail, rescaled)``:
    ``data_lines[i]`` is the 0-based line of frame ``i``; ``mutated_line`` is the
    0-based index of the (last) line the mutation touched, None for no change;
    ``rescaled`` says the units row was touched, so values may change by a unit factor.
    """
    kind = draw(st.sampled_from(["vicon", "plain"]))
    n = draw(st.integers(2, 12))
    values = mm_values(n, 3, seed=draw(st.integers(0, 3)))
    if kind == "vicon":
        lines = nexus_lines(values, units=draw(st.sampled_from([None, "mm"])), analog=draw(st.booleans()))
        start = first_data_line(lines) - 1
        expected = values[:, 1] / 1000
        units_index = start - 1 if lines[start - 1].startswith(",") else None
        header_index = start - 1 - (1 if units_index is not None else 0)
        coord_cols = (4, 5, 6)
    else:
        lines = plain_lines(values[:, 1])
        start, header_index, coord_cols, units_index = 1, 0, (1, 2, 3), None
        expected = values[:, 1] / 1000
    data_lines = list(range(start, start + n))
    mutation = draw(st.sampled_from(["none", "truncate_row", "truncate_file", "cell_text", "header", "empty", "duplicate", "huge", "bad_byte"]))
    mutated, must_fail = None, False
    lines = list(lines)
    if mutation == "truncate_row":
        i = draw(st.sampled_from(data_lines))
        lines[i] = lines[i][: draw(st.integers(0, len(lines[i])))]
        mutated = i
    elif mutation == "truncate_file":
        text = "\n".join(lines)
        cut = draw(st.integers(0, len(text)))
        lines = text[:cut].split("\n")
        mutated = min(len(lines) - 1, data_lines[-1])
    elif mutation == "cell_text":
        i = draw(st.integers(0, len(lines) - 1))
        cells = lines[i].split(",")
        cells[draw(st.integers(0, len(cells) - 1))] = draw(_TEXT)
        lines[i] = ",".join(cells)
        mutated = i
    elif mutation == "header":
        cells = lines[header_index].split(",")
        if draw(st.booleans()):
            cells[draw(st.integers(0, len(cells) - 1))] = draw(_TEXT)
            lines[header_index] = ",".join(cells)
        else:
            lines[header_index] = draw(_TEXT)
        mutated = header_index
    elif mutation == "empty":
        lines = [draw(st.sampled_from(["", " ", "\ufeff", ",,,"]))]
        must_fail = True
    elif mutation == "duplicate":
        if kind == "vicon":
            names_line = next(k for k, line in enumerate(lines) if line.startswith(",SHO1"))
            lines[names_line] = lines[names_line].replace(draw(st.sampled_from(["SHO1", "HAN2"])), "HAN1")
        else:
            lines[0] = draw(st.sampled_from(["t,x,x,z", "t,t,y,z", "x,y,y"]))
        must_fail = True
    elif mutation == "huge":
        i = draw(st.sampled_from(data_lines))
        cells = lines[i].split(",")
        value = draw(_HUGE)
        cells[draw(st.sampled_from(coord_cols))] = value
        lines[i] = ",".join(cells)
        mutated = i
        must_fail = value != "NaN"
    elif mutation == "bad_byte":
        i = draw(st.integers(0, len(lines) - 1))
        lines[i] = lines[i] + "\udcff"  # written with surrogateescape: a lone 0xff byte
        mutated = i
        must_fail = i <= data_lines[-1]  # bytes after the frames may never be decoded
    rescaled = mutated is not None and mutated == units_index  # e.g. 'mm' -> 'm'
    return kind, lines, data_lines, expected, mutated, must_fail, rescaled


@pytest.fixture(scope="module")
def mutant_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("mutants")


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=mutated_files())
def test_property_mutated_csv_loads_or_raises_recording_error(mutant_dir, case):
    kind, lines, data_lines, expected, mutated, must_fail, rescaled = case
    path = mutant_dir / f"mutant_{kind}.csv"
    path.write_bytes("\n".join(lines).encode("utf-8", "surrogateescape"))
    try:
        traj = read_recording(path, marker="HAN1", rate=100.0)
    except RecordingError as exc:
        message = str(exc)
        assert path.name in message and "\n" not in message
        return
    except Exception as exc:  # pragma: no cover - the property under test
        raise AssertionError(f"{type(exc).__name__} escaped: {exc}") from exc
    assert not must_fail, "a mutation that must be rejected was accepted"
    positions = traj.positions
    assert positions.ndim == 2 and positions.shape[1] == 3 and positions.dtype == np.float64
    finite = np.isfinite(positions)
    assert (finite | np.isnan(positions)).all()
    assert (np.abs(positions[finite]) <= MAX_ABS_POSITION_M).all()
    assert traj.valid.sum() >= 2 and traj.rate > 0
    # Frames before the mutated line are exactly the expected metres (up to a unit factor
    # when the units row was edited); a file whose frame rows are untouched loads in full.
    if mutated is None or mutated < data_lines[0]:
        intact = len(data_lines)
        assert positions.shape == expected.shape
    elif mutated > data_lines[-1]:  # after the frames: they all load (extra rows only if it made new frames)
        intact = len(data_lines)
        assert len(positions) >= len(expected)
    else:
        intact = min(sum(1 for k in data_lines if k < mutated), len(positions))
    if rescaled:
        factors = [f for f in (1.0, 10.0, 1000.0) if np.allclose(positions[:intact], expected[:intact] * f, rtol=1e-12)]
        assert factors, "units row edit changed values by something other than a unit factor"
    else:
        np.testing.assert_allclose(positions[:intact], expected[:intact], rtol=1e-12)
