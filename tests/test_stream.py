"""`python -m phase_rl.stream`: stdin and LSL give the phases `estimate` gives, and bad input is one line."""

from __future__ import annotations

import io
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from phase_rl.data.recordings import read_recording
from phase_rl.errors import PhaseRLError
from phase_rl.serving.online import OnlinePhaseEstimator
from phase_rl.stream import StreamConfig, channel_layout, main, parse, run_lsl

pytestmark = pytest.mark.slow  # subprocess and LSL streams

NEXUS = Path(__file__).resolve().parent / "data" / "vicon_nexus_trajectories.csv"
MARKERS = ("SHO1", "HAN1", "HAN2")  # HAN2 has 12 occluded samples
SAMPLES = 100  # calibration.samples: warm-up 110 of the recording's 600 samples
ATOL = 2e-5  # stdin phases are written with 6 decimals; float32 sums differ a little between
# 3 markers in one batch (the stream) and one at a time (estimate): another BLAS kernel order
# (measured up to 1.0e-5 rad, ~40 float32 ulps of a phase near pi)
# (SHO1, which moves 3 mm peak to peak: 6e-6 with the shipped estimator; the
# recurrence can amplify it on such a still marker, docs/streaming.md)
TEXT_ATOL = 1e-6  # the same batch: only the 6 decimals of the text differ


def stream_cli(*args, stdin=None, timeout=120):
    """``python -m phase_rl.stream`` with the eager step (the reference; the compiled one is
    tested equal to it in tests/test_export.py) unless ``args`` name a backend."""
    args = args if any(a.startswith("backend=") for a in args) else (*args, "backend=torch")
    return subprocess.run(
        [sys.executable, "-m", "phase_rl.stream", *args], input=stdin, capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def recording():
    """``{marker: positions [T, 3] metres}`` and the time axis of the sample Nexus recording."""
    trajectories = {m: read_recording(NEXUS, marker=m) for m in MARKERS}
    return {m: t.positions for m, t in trajectories.items()}, trajectories["HAN1"].times


@pytest.fixture(scope="module")
def online():
    return OnlinePhaseEstimator.from_checkpoint(calibration_samples=SAMPLES, backend="torch")


def expected(online, positions):
    """What `estimate` gives on one marker: phases and valid flags [T]."""
    phases = online.estimate(positions, rate=100.0)
    return phases, online.measured.copy()


def stepped(online, positions):
    """What the API's ``step`` gives on the markers ``positions [T, n, 3]`` as one batch, the
    stream's own computation: phases and valid flags [T, n]."""
    online.reset(positions.shape[1])
    phases, valid = [], []
    for sample in positions:
        phases.append(online.step(sample))
        valid.append(np.asarray(online.measured).copy())
    return np.stack(phases), np.stack(valid)


def assert_same_phases(got, want, atol=ATOL):
    assert np.array_equal(np.isnan(got), np.isnan(want)), "NaN at other places"
    both = ~np.isnan(want)
    assert both.sum() > 400
    error = np.abs(np.angle(np.exp(1j * (got[both] - want[both]))))
    assert error.max() <= atol, error.max()


def one_error_line(result, *words):
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


# --------------------------------------------------------------------------- stdin


def test_stdin_pipe_equals_estimate(recording, online):
    positions, times = recording
    header = "t," + ",".join(f"{m}_{a}" for m in MARKERS for a in "XYZ")
    rows = [
        f"{t!r}," + ",".join("" if np.isnan(v) else repr(v) for m in MARKERS for v in positions[m][i].tolist())
        for i, t in enumerate(times.tolist())
    ]
    result = stream_cli("source=stdin", f"calibration.samples={SAMPLES}", stdin="\n".join([header] + rows) + "\n")
    assert result.returncode == 0, result.stderr
    out = result.stdout.splitlines()
    assert out[0] == "t,phase_SHO1,valid_SHO1,phase_HAN1,valid_HAN1,phase_HAN2,valid_HAN2"
    table = np.genfromtxt(out[1:], delimiter=",")
    assert table.shape == (600, 7)
    np.testing.assert_array_equal(table[:, 0], times)
    batch_phases, batch_valid = stepped(online, np.stack([positions[m] for m in MARKERS], 1))
    for k, marker in enumerate(MARKERS):
        assert_same_phases(table[:, 1 + 2 * k], batch_phases[:, k], atol=TEXT_ATOL)
        phases, valid = expected(online, positions[marker])
        assert_same_phases(table[:, 1 + 2 * k], phases)  # one marker at a time: to float32 kernel order
        np.testing.assert_array_equal(table[:, 2 + 2 * k].astype(bool), valid)
        np.testing.assert_array_equal(batch_valid[:, k], valid)
    summary = result.stderr.strip().splitlines()
    assert len(summary) == 1 and summary[0].startswith("stream: 600 samples x 3 markers") and "end of input" in summary[0]


def test_stdin_one_marker_in_mm_without_header(recording, online):
    """``t,x,y,z`` lines, ``nan`` for gaps, unit=mm: the same as estimate on those millimetres."""
    positions, times = recording
    mm = positions["HAN2"] * 1000.0
    lines = "".join(f"{t!r}," + ",".join(repr(v) for v in row.tolist()) + "\n" for t, row in zip(times.tolist(), mm))
    assert "nan" in lines
    result = stream_cli("source=stdin", "unit=mm", f"calibration.samples={SAMPLES}", "header=false", stdin=lines)
    assert result.returncode == 0, result.stderr
    table = np.genfromtxt(result.stdout.splitlines(), delimiter=",")
    phases, valid = expected(online, mm * 0.001)
    assert (~valid[200:]).any()  # the gaps are extrapolated, flagged 0
    assert_same_phases(table[:, 1], phases)
    np.testing.assert_array_equal(table[:, 2].astype(bool), valid)


def test_stdin_malformed_line_stops_with_its_number():
    lines = "t,x,y,z\n" + "".join(f"{i / 100!r},0.1,0.2,0.3\n" for i in range(3)) + "0.03,0.1,oops,0.3\n0.04,0.1,0.2,0.3\n"
    result = stream_cli("source=stdin", stdin=lines)
    one_error_line(result, "stdin line 5", "column 3", "'oops'")
    assert len(result.stdout.splitlines()) == 4  # header + the 3 good lines, written before the error


def test_stdin_wrong_field_count_in_process(monkeypatch, capsys):
    monkeypatch.setattr(sys, "stdin", io.StringIO("0.0,0.1,0.2,0.3\n0.01,0.1,0.2\n"))
    assert main(["source=stdin"]) == 2
    captured = capsys.readouterr()
    assert captured.err == "error: stdin line 2: 3 fields, expected 4 as on the first data line\n"
    assert captured.out.splitlines() == ["t,phase,valid", "0.0,nan,0"]


# --------------------------------------------------------------------------- layout (no LSL needed)


def test_channel_labels_name_markers():
    labels = ["HAN1_X", "HAN1_Y", "HAN1_Z", "Sub:WRI:X", "Sub:WRI:Y", "Sub:WRI:Z", "RB_qx", "RB_qy"]
    layout = channel_layout("s", 8, labels, ["mm"] * 6 + [""] * 2)
    assert layout.markers == ("HAN1", "Sub:WRI")
    np.testing.assert_array_equal(layout.columns, [[0, 1, 2], [3, 4, 5]])
    np.testing.assert_array_equal(layout.scales, np.full((2, 3), 1e-3))
    picked = channel_layout("s", 8, labels, ["millimeters"] * 8, wanted=["WRI"])
    assert picked.markers == ("Sub:WRI",) and picked.columns.tolist() == [[3, 4, 5]]
    # XDF MoCap metadata: <marker> and <type>PositionX, whatever the labels
    xdf = channel_layout("s", 4, ["a", "b", "c", "d"], ["m"] * 4, marker_tags=["H"] * 4,
                         type_tags=["PositionX", "PositionY", "PositionZ", "Residual"])  # fmt: skip
    assert xdf.markers == ("H",) and xdf.columns.tolist() == [[0, 1, 2]]
    # no labels: consecutive triples, named 1, 2, ...
    plain = channel_layout("s", 6, default_unit="m", wanted=["2"])
    assert plain.markers == ("2",) and plain.columns.tolist() == [[3, 4, 5]]
    with pytest.raises(PhaseRLError, match="no marker 'FOO'; markers: HAN1, Sub:WRI"):
        channel_layout("s", 8, labels, ["mm"] * 8, wanted=["FOO"])
    with pytest.raises(PhaseRLError, match="states no unit; pass unit=mm"):
        channel_layout("s", 3, ["H_X", "H_Y", "H_Z"])
    with pytest.raises(PhaseRLError, match="'furlong' is not a length unit"):
        channel_layout("s", 3, ["H_X", "H_Y", "H_Z"], ["furlong"] * 3)
    with pytest.raises(PhaseRLError, match="neither labelled"):
        channel_layout("s", 4, default_unit="m")


def test_options_are_checked():
    assert isinstance(parse(["source=lsl", "markers=[HAN1,WRI]"]), StreamConfig)
    for argv, words in [
        ([], "missing source="),
        (["source=file"], "must be lsl or stdin"),
        (["source=lsl", "calibration.samples=null"], "calibration.samples=null"),
        (["source=lsl", "lsl.nmae=x"], "nmae"),
    ]:
        with pytest.raises(PhaseRLError, match=words):
            parse(argv)


# --------------------------------------------------------------------------- LSL


def mocap_outlet(pylsl, name, markers, unit="millimeters"):
    """An outlet like a mocap bridge's: MoCap type, float32 mm, labels MARKER_X/_Y/_Z."""
    info = pylsl.StreamInfo(name, "MoCap", 3 * len(markers), 100.0, pylsl.cf_float32, f"{name}_src")
    channels = info.desc().append_child("channels")
    for marker in markers:
        for axis in "XYZ":
            channel = channels.append_child("channel")
            channel.append_child_value("label", f"{marker}_{axis}")
            channel.append_child_value("unit", unit)
    return pylsl.StreamOutlet(info)


def pull(pylsl, inlet, count, timeout=60.0):
    samples, stamps = [], []
    deadline = time.monotonic() + timeout
    while len(stamps) < count and time.monotonic() < deadline:
        chunk, ts = inlet.pull_chunk(timeout=0.5, max_samples=1024, min_samples=1)
        samples += chunk
        stamps += ts
    return np.asarray(samples, dtype=np.float64), np.asarray(stamps)


def test_lsl_replay_equals_estimate(pylsl, recording, online):
    positions, _ = recording
    name = f"mocap_{uuid.uuid4().hex[:12]}"
    mm = np.concatenate([positions[m] for m in MARKERS], 1).astype(np.float32) * np.float32(1000.0)  # [T, 9]
    outlet = mocap_outlet(pylsl, name, MARKERS)
    process = subprocess.Popen(
        [sys.executable, "-m", "phase_rl.stream", "source=lsl", f"lsl.name={name}", "lsl.timeout_s=60",
         "markers=[HAN2,HAN1]", f"calibration.samples={SAMPLES}", f"max_samples={len(mm)}", "backend=torch"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        found = pylsl.resolve_byprop("name", f"{name}_phase", 1, 60.0)
        assert found, "the phase outlet did not appear"
        inlet = pylsl.StreamInlet(found[0])  # recover: a lost stream's last samples are not thrown away
        info = inlet.info(timeout=10)
        inlet.open_stream(timeout=10)
        assert outlet.wait_for_consumers(60.0)
        t0 = pylsl.local_clock()
        stamps_in = t0 + np.arange(len(mm)) / 100.0
        outlet.push_chunk(mm, stamps_in.tolist())
        phases, stamps = pull(pylsl, inlet, len(mm))
        stdout, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 0, stderr
    assert stdout == "" and "stopped: max_samples=600 reached" in stderr.strip().splitlines()[-1]
    assert (info.type(), info.channel_count(), info.nominal_srate()) == ("Phase", 2, 100.0)
    channel = info.desc().child("channels").child("channel")
    assert [channel.child_value("label"), channel.next_sibling().child_value("label")] == ["HAN2", "HAN1"]
    assert phases.shape == (600, 2)
    np.testing.assert_array_equal(stamps, stamps_in)  # each phase carries its input sample's timestamp
    for k, marker in enumerate(["HAN2", "HAN1"]):
        want, _ = expected(online, mm[:, [3 * MARKERS.index(marker) + a for a in range(3)]].astype(np.float64) * 0.001)
        assert_same_phases(phases[:, k], want)


def test_lsl_wrong_marker_and_no_stream(pylsl):
    name = f"mocap_{uuid.uuid4().hex[:12]}"
    outlet = mocap_outlet(pylsl, name, MARKERS)
    result = stream_cli("source=lsl", f"lsl.name={name}", "markers=[HAN1,WRIST]", "lsl.timeout_s=30")
    one_error_line(result, f"LSL stream '{name}'", "no marker 'WRIST'", "SHO1, HAN1, HAN2")
    del outlet
    missing = f"nothing_{uuid.uuid4().hex[:12]}"
    result = stream_cli("source=lsl", f"lsl.name={missing}", "lsl.timeout_s=0.5")
    one_error_line(result, "no LSL input", f"name '{missing}'", "type 'Mocap'")


def test_lsl_stops_when_the_input_is_lost(pylsl, recording):
    """In-process: the outlet goes away mid-run; the loop ends cleanly with its summary."""
    positions, _ = recording
    name = f"mocap_{uuid.uuid4().hex[:12]}"
    outlet = mocap_outlet(pylsl, name, ["HAN1"], unit="m")
    cfg = parse(["source=lsl", f"lsl.name={name}", "lsl.valid_channels=true", "calibration.samples=20"])
    opened, result = threading.Event(), {}

    def target():
        try:
            result["summary"] = run_lsl(cfg, ready=lambda info: opened.set())
        except Exception as error:  # noqa: BLE001 (reported by the assertions below)
            result["error"] = error
        finally:
            opened.set()

    thread = threading.Thread(target=target)
    thread.start()
    try:
        assert opened.wait(60) and "error" not in result, result.get("error")
        assert outlet.wait_for_consumers(10)
        outlet.push_chunk(positions["HAN1"][:100].astype(np.float32), 0.0)
        time.sleep(2.0)  # the loop takes well under a second for 100 samples
        del outlet  # the mocap system goes away
    finally:
        thread.join(30)
    assert "summary" in result, result
    assert "stopped: input stream lost" in result["summary"] and "100 samples x 1 markers (HAN1)" in result["summary"]
