"""``python -m phase_rl.estimate`` on several files and several markers at once, and its
refusals before any work."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from phase_rl import estimate
from phase_rl.data.recordings import SUPPORTED_SUFFIXES, read_recording
from phase_rl.serving.online import OnlinePhaseEstimator

DATA = Path(__file__).resolve().parent / "data"
NEXUS = DATA / "vicon_nexus_trajectories.csv"
OBJECTS = DATA / "objects_export.csv"
MARKERS = ("SHO1", "HAN1", "HAN2")


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture
def study(tmp_path) -> Path:
    """A folder of two recordings (and a file that is not one, which a folder input skips)."""
    folder = tmp_path / "study"
    folder.mkdir()
    shutil.copy(NEXUS, folder / "trial1.csv")
    shutil.copy(NEXUS, folder / "trial2.csv")
    (folder / "notes.txt").write_text("not a recording")
    return folder


def test_all_markers_of_a_folder_are_the_streaming_step(study, tmp_path, capsys):
    out = tmp_path / "phases"
    assert estimate.main([f"input={study}", f"output={out}", "markers=all", "calibration.samples=100"]) == 0
    summary = capsys.readouterr().out.strip().splitlines()
    assert sorted(p.name for p in out.iterdir()) == ["trial1.csv", "trial2.csv"]
    assert len(summary) == 3 and "2 recordings, 6 markers" in summary[-1]
    table = np.genfromtxt(out / "trial1.csv", delimiter=",", names=True)
    assert table.dtype.names == ("t", *(f"{kind}_{m}" for m in MARKERS for kind in ("phase", "valid")))

    online = OnlinePhaseEstimator.from_checkpoint(calibration_samples=100, backend="torch")
    online.reset(len(MARKERS))
    positions = np.stack([read_recording(NEXUS, marker=m).positions for m in MARKERS], 1)
    for t, sample in enumerate(positions):
        phases = online.step(sample)
        for i, marker in enumerate(MARKERS):
            # the CSV's six decimals, and the fast path's 1e-5 rad
            assert table[f"phase_{marker}"][t] == pytest.approx(phases[i], abs=1.1e-5, nan_ok=True)
            assert table[f"valid_{marker}"][t] == int(online.measured[i])
    np.testing.assert_array_equal(np.genfromtxt(out / "trial2.csv"), np.genfromtxt(out / "trial1.csv"))


def test_a_glob_with_a_list_of_markers(study, tmp_path, capsys):
    out = tmp_path / "phases"
    argv = [f"input={study}/trial*.csv", f"output={out}", "markers=[HAN2,HAN1]", "calibration.samples=100"]
    assert estimate.main(argv) == 0
    table = np.genfromtxt(out / "trial2.csv", delimiter=",", names=True)
    assert table.dtype.names == ("t", "phase_HAN2", "valid_HAN2", "phase_HAN1", "valid_HAN1")
    single = tmp_path / "han1.csv"
    assert estimate.main([f"input={study / 'trial2.csv'}", f"output={single}", "marker=HAN1", "calibration.samples=100"]) == 0
    alone = np.genfromtxt(single, delimiter=",", names=True)
    assert alone.dtype.names == ("t", "phase", "valid")
    np.testing.assert_allclose(alone["phase"], table["phase_HAN1"], atol=1.1e-5)


def _unreadable(study: Path) -> list[str]:
    (study / "trial3.csv").write_text("TRAJECTORIES\nnot,a,vicon,file\n")
    return [f"input={study}", "output={out}", "markers=all"]


@pytest.mark.parametrize("case, message", [
    (lambda study: [f"input={study}/*.c3d", "output={out}"], "*.c3d: no file matches"),
    (_unreadable, "trial3.csv"),
    (lambda study: [f"input={study}", "output={out}", "markers=[HAN1,NOPE]"], "NOPE"),
    (lambda study: [f"input={study}", "output={file}", "markers=all"], "is a file; with several inputs"),
    (lambda study: [f"input={study}", "output={out}", "marker=HAN1", "markers=all"], "give one of them"),
    (lambda study: [f"input={study}", "output={out}", "markers=[HAN1,HAN1]"], "named twice"),
], ids=["no-match", "unreadable-among-many", "unknown-marker", "output-is-a-file", "marker-and-markers", "twice"])
def test_bad_input_is_one_line_before_any_output(study, tmp_path, capsys, case, message):
    out, file = tmp_path / "phases", tmp_path / "o.csv"
    file.write_text("kept")
    argv = [a.format(out=out, file=file) for a in case(study)]
    assert estimate.main(argv) == 2
    assert message in one_error_line(capsys.readouterr().err)
    assert not out.exists() and file.read_text() == "kept"


def test_two_recordings_that_would_write_the_same_csv(study, tmp_path, capsys):
    np.savez(study / "trial1.npz", positions=np.zeros((300, 3)))
    assert estimate.main([f"input={study}/trial1.*", f"output={tmp_path / 'phases'}"]) == 2
    assert "would both write trial1.csv" in one_error_line(capsys.readouterr().err)


def test_the_folder_suffixes_are_the_readers():
    assert estimate.SUFFIXES == SUPPORTED_SUFFIXES
