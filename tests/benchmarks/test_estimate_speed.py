"""Speed of ``estimate`` on whole recordings: the fast path against the streaming step.

Run: python -m pytest tests/benchmarks/test_estimate_speed.py -m benchmark -s
Targets (issue 29): one 45 s, 100 Hz marker in <= 1 s of compute after start-up on one core
(>= 45x real time); 30 such files in one ``python -m phase_rl.estimate input=DIR output=DIR``
call in <= 60 s wall (interpreter start included). Baseline measured in the same run: the same
marker through ``OnlinePhaseEstimator.step``, sample by sample (what ``estimate`` ran before).
"""

from __future__ import annotations

import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from helpers import oscillation

from phase_rl.serving.online import OnlinePhaseEstimator

pytestmark = pytest.mark.benchmark
SECONDS, RATE, FILES = 45.0, 100.0, 30


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


def recording(seed: int) -> np.ndarray:
    """One marker, 45 s at 100 Hz, metres, with a 0.3 s occlusion."""
    positions = oscillation(SECONDS, RATE, frequency=0.5 + 0.03 * seed, seed=seed)
    positions[1500:1530] = np.nan
    return positions


def test_one_marker_fast_path_against_the_streaming_step(benchmark):
    online = OnlinePhaseEstimator.from_checkpoint()
    positions = recording(0)
    online.estimate(positions[:400])  # start-up (first calls), outside the timing

    started = time.perf_counter()
    online.reset(1)
    for sample in positions:
        online.step(sample[None])
    step_s = time.perf_counter() - started

    benchmark.pedantic(online.estimate, args=(positions,), rounds=3, iterations=1)
    fast_s = benchmark.stats.stats.median
    benchmark.extra_info.update(step_s=step_s, fast_s=fast_s, ratio=step_s / fast_s, real_time=SECONDS / fast_s)
    print(f"\n45 s marker: streaming step {step_s:.2f} s, fast path {fast_s:.3f} s median "
          f"({step_s / fast_s:.0f}x faster, {SECONDS / fast_s:.0f}x real time)")
    assert fast_s <= 1.0


def test_thirty_files_in_one_call(tmp_path):
    study, out = tmp_path / "study", tmp_path / "phases"
    study.mkdir()
    for seed in range(FILES):
        np.savez(study / f"trial{seed:02d}.npz", positions=recording(seed), rate=RATE)
    started = time.perf_counter()
    result = subprocess.run([sys.executable, "-m", "phase_rl.estimate", f"input={study}", f"output={out}"],
                            capture_output=True, text=True, check=False)
    wall_s = time.perf_counter() - started
    assert result.returncode == 0, result.stderr
    assert len(list(out.glob("*.csv"))) == FILES
    print(f"\n{FILES} files of 45 s in one call: {wall_s:.1f} s wall")
    assert wall_s <= 60.0
