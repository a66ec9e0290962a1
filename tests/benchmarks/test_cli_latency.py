"""How long a user's mistake takes to be refused, interpreter start included.

Run: python -m pytest tests/benchmarks -m benchmark
Targets (issue 27): an argument error of estimate, export, stream or report in <= 1 s; a
train error caught before the work (an unknown experiment, stage or key, a wrong type) in
<= 1.5 s. The fastest of three runs counts (the host is noisy).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.benchmark

NEXUS = Path(__file__).resolve().parent.parent / "data" / "vicon_nexus_trajectories.csv"
CASES = [
    (1.0, "phase_rl.estimate", ["input={tmp}", "output={tmp}/o.csv"]),
    (1.0, "phase_rl.estimate", ["input=" + str(NEXUS), "output=/proc/o.csv"]),
    (1.0, "phase_rl.export", ["format=tflite", "output={tmp}/o.onnx"]),
    (1.0, "phase_rl.stream", ["source=stdin", "backend=tpu"]),
    (1.0, "phase_rl.report", ["{tmp}/none"]),
    (1.5, "phase_rl.train", ["+experiment=nope"]),
    (1.5, "phase_rl.train", ["stages=[estimator,typo]"]),
    (1.5, "phase_rl.train", ["model.hiden_size=64"]),
    (1.5, "phase_rl.train", ["model.hidden_size=many"]),
]


def fastest(args: list[str], cwd: Path, tries: int = 3) -> tuple[int, float]:
    times, code = [], None
    for _ in range(tries):
        started = time.perf_counter()
        code = subprocess.run([sys.executable, "-m", *args], capture_output=True, cwd=cwd).returncode
        times.append(time.perf_counter() - started)
    return code, min(times)


@pytest.mark.parametrize("limit, command, argv", CASES)
def test_a_mistake_is_refused_in_time(tmp_path, limit, command, argv):
    code, seconds = fastest([command, *[a.format(tmp=tmp_path) for a in argv], f"hydra.run.dir={tmp_path}/run"]
                            if command == "phase_rl.train" else [command, *[a.format(tmp=tmp_path) for a in argv]],
                            cwd=tmp_path)
    print(f"{command} {' '.join(argv)}: {seconds:.2f} s (limit {limit} s)")
    assert code == 2 and seconds <= limit, f"{seconds:.2f} s"
