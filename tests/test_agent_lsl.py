"""`python -m phase_rl.agent source=lsl` on a local LSL loopback: the rows equal the file replay's."""

from __future__ import annotations

import csv
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest

from phase_rl import agent
from phase_rl.data.recordings import list_markers, read_recording

pytestmark = pytest.mark.slow  # a subprocess and LSL streams

GROUP = Path(__file__).resolve().parent / "data" / "coupled_group_7.csv"
SAMPLES = 600


def group_outlet(pylsl, name: str, markers: list[str]):
    """A mocap bridge's outlet of the group: MoCap type, float64 metres, labels P1_X, P1_Y, ..."""
    info = pylsl.StreamInfo(name, "MoCap", 3 * len(markers), 100.0, pylsl.cf_double64, f"{name}_src")
    channels = info.desc().append_child("channels")
    for marker in markers:
        for axis in "XYZ":
            channel = channels.append_child("channel")
            channel.append_child_value("label", f"{marker}_{axis}")
            channel.append_child_value("unit", "meters")
    return pylsl.StreamOutlet(info)


def rows(path: Path) -> list[list[str]]:
    with path.open() as handle:
        return list(csv.reader(handle))


def test_lsl_loopback_equals_the_file_replay(pylsl, tmp_path):
    markers = list_markers(GROUP)
    positions = np.concatenate([read_recording(GROUP, marker=m).positions for m in markers], 1)[:SAMPLES]  # [T, 21] m
    name = f"group_{uuid.uuid4().hex[:12]}"
    outlet = group_outlet(pylsl, name, markers)
    live_csv, file_csv = tmp_path / "lsl.csv", tmp_path / "file.csv"
    process = subprocess.Popen(
        [sys.executable, "-m", "phase_rl.agent", "source=lsl", f"lsl.name={name}", "lsl.timeout_s=60",
         f"max_samples={SAMPLES}", f"output={live_csv}", "backend=torch"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        found = pylsl.resolve_byprop("name", f"{name}_agent", 1, 60.0)
        assert found, "the agent's outlet did not appear"
        inlet = pylsl.StreamInlet(found[0])
        info = inlet.info(timeout=10)
        inlet.open_stream(timeout=10)
        assert outlet.wait_for_consumers(60.0)
        stamps_in = pylsl.local_clock() + np.arange(SAMPLES) / 100.0
        outlet.push_chunk(positions, stamps_in.tolist())
        received, stamps = [], []
        while len(stamps) < SAMPLES:
            chunk, ts = inlet.pull_chunk(timeout=30, max_samples=1024, min_samples=1)
            assert ts, "the agent's outlet went quiet"
            received += chunk
            stamps += ts
        _, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 0, stderr
    assert f"stopped: max_samples={SAMPLES} reached" in stderr.strip().splitlines()[-1]
    assert agent.main(["source=file", f"input={GROUP}", f"max_samples={SAMPLES}", f"output={file_csv}", "backend=torch"]) == 0
    live, replayed = rows(live_csv), rows(file_csv)
    assert live[0] == replayed[0] == list(agent.session_columns())
    assert [r[1:] for r in live[1:]] == [r[1:] for r in replayed[1:]]  # every column but t, to the digit
    np.testing.assert_allclose([float(r[0]) for r in live[1:]], stamps_in, rtol=0, atol=1e-6)  # t: the input's timestamps
    channel = info.desc().child("channels").child("channel")
    assert (info.type(), info.channel_count(), channel.child_value("label")) == ("Agent", 8, "agent_phase")
    np.testing.assert_array_equal(stamps, stamps_in)
    values = np.array([r[1:] for r in replayed[1:]], dtype=float)
    np.testing.assert_allclose(np.asarray(received), values, rtol=0, atol=1e-6)  # the outlet: the same rows (CSV: 6 decimals)
