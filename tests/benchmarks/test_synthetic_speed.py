"""Generating the default synthetic protocol (288 trajectories, 30-60 s at 100 Hz).

Run: python -m pytest tests/benchmarks -m benchmark
Target: <= 30 s on this 2-core machine (the dataset is generated, not downloaded, at a fresh
install's first run).
"""

from __future__ import annotations

import time

import pytest

from phase_rl.data import synthetic
from phase_rl.data.config import SyntheticConfig

pytestmark = pytest.mark.benchmark


def test_the_default_protocol_is_generated_in_30_seconds():
    start = time.perf_counter()
    data = synthetic.generate(SyntheticConfig())
    seconds = time.perf_counter() - start
    print(f"default synthetic protocol: {len(data)} trajectories in {seconds:.1f} s")
    assert len(data) == 288 and seconds <= 30.0
