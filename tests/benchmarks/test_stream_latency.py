"""Added latency of the stream loop for 24 markers at 100 Hz, one torch thread.

Run: python -m pytest tests/benchmarks/test_stream_latency.py -m benchmark -s
Target (issue): `python -m phase_rl.stream` keeps up with 100 Hz for 24 markers with
<= 2 ms added latency per sample (a sample's arrival in the inlet -> its phase pushed).

Measured here, in one run:
* baseline: the bare ``OnlinePhaseEstimator.step`` for 24 markers (pytest-benchmark);
* the loop body: ``PhaseStream`` (channel selection, mm -> m, step) + ``push_chunk`` to a
  real outlet, per sample (pytest-benchmark);
* real time: ``python -m phase_rl.stream source=lsl`` in its own process, fed by an outlet
  that pushes 24 markers at 100 Hz for 20 s; the stream's own added latency (arrival ->
  push, from its summary, after warm-up), the end-to-end latency a consumer sees (input
  push -> phase received, two LSL hops included), the largest backlog and whether every
  sample came back (keeps up).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest
import torch

from phase_rl.serving.online import OnlinePhaseEstimator
from phase_rl.stream import PhaseStream, channel_layout

pytestmark = pytest.mark.benchmark
N = 24
RATE = 100.0
SECONDS = 20
CALIBRATION = 20  # a short warm-up (0.3 s), so almost every sample is timed
TARGET_MS = 2.0


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def pylsl():
    pylsl = pytest.importorskip("pylsl")
    try:
        pylsl.util.set_config_content("[log]\nlevel = -3\n")  # quiet liblsl (before its first use)
    except Exception:  # noqa: BLE001 (older liblsl)
        pass
    return pylsl


def mocap_mm(samples: int) -> np.ndarray:
    """24 oscillating markers, ``[T, 72]`` float32 millimetres (frequencies 0.5-1.5 Hz, own axes)."""
    rng = np.random.default_rng(0)
    t = np.arange(samples) / RATE
    columns = []
    for k in range(N):
        frequency, amplitude = rng.uniform(0.5, 1.5), rng.uniform(50, 150)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        offset = rng.uniform(-1000, 1000, 3)
        columns.append(offset + amplitude * np.cos(2 * np.pi * frequency * t + k)[:, None] * axis + rng.normal(0, 1, (samples, 3)))
    return np.concatenate(columns, 1).astype(np.float32)


def labels():
    return [f"M{k:02d}_{a}" for k in range(N) for a in "XYZ"]


def _stats(benchmark, label: str) -> tuple[float, float]:
    data = np.asarray(benchmark.stats.stats.data)
    median, p99 = np.median(data) * 1e3, np.percentile(data, 99) * 1e3
    benchmark.extra_info.update(median_ms=median, p99_ms=p99)
    print(f"\n{label}: median {median:.3f} ms, p99 {p99:.3f} ms ({len(data)} rounds)")
    return median, p99


def _warmed_up_estimator():
    """The shipped estimator past its warm-up on N markers, and the samples that follow (metres)."""
    online = OnlinePhaseEstimator.from_checkpoint(calibration_samples=CALIBRATION)
    online.reset(N)
    positions = mocap_mm(2000).astype(np.float64).reshape(-1, N, 3) * 1e-3
    for sample in positions[:100]:
        online.step(sample)
    return online, iter(np.tile(positions[100:], (50, 1, 1)))


def test_baseline_bare_step_24(benchmark):
    online, samples = _warmed_up_estimator()
    benchmark.pedantic(lambda: online.step(next(samples)), rounds=3000, warmup_rounds=100)
    _stats(benchmark, f"baseline: bare OnlinePhaseEstimator.step, {N} markers")


def test_baseline_bare_step_24_paced_100hz(benchmark):
    """The same step, called every 10 ms as a live stream calls it: caches and clocks are cold
    after each pause, so this, not the back-to-back number, is what the stream loop can reach."""
    online, samples = _warmed_up_estimator()
    benchmark.pedantic(lambda: online.step(next(samples)), setup=lambda: time.sleep(1 / RATE), rounds=1000)
    _stats(benchmark, f"baseline: bare OnlinePhaseEstimator.step, {N} markers, one call every {1e3 / RATE:g} ms")


def test_loop_body_24(benchmark, pylsl):
    online = OnlinePhaseEstimator.from_checkpoint(calibration_samples=CALIBRATION)
    layout = channel_layout("bench", 3 * N, labels(), ["mm"] * 3 * N)
    stream = PhaseStream(online, layout)
    name = f"bench_{uuid.uuid4().hex[:8]}"
    outlet = pylsl.StreamOutlet(pylsl.StreamInfo(name, "Phase", N, RATE, pylsl.cf_float32, name))
    values = mocap_mm(2000)
    sample = np.empty((1, N), dtype=np.float32)

    def body(row):  # what run_lsl does per sample of a one-sample chunk
        phase, _ = stream.step(stream.positions(row[None])[0], 0.0)
        sample[0] = phase
        outlet.push_chunk(sample, 1.0)

    for row in values[:100]:
        body(row)
    rows = iter(np.tile(values[100:], (50, 1)))
    benchmark.pedantic(lambda: body(next(rows)), rounds=3000, warmup_rounds=100)
    _stats(benchmark, f"stream loop body (select + scale + step + push), {N} markers")


@pytest.mark.parametrize("backend", ["torch", "compile", "onnxruntime"])
def test_stream_keeps_up_100hz_24(benchmark, pylsl, backend):
    total = int(SECONDS * RATE)
    values = mocap_mm(total)
    name = f"bench_{uuid.uuid4().hex[:8]}"
    info = pylsl.StreamInfo(name, "MoCap", 3 * N, RATE, pylsl.cf_float32, name)
    channels = info.desc().append_child("channels")
    for label in labels():
        channel = channels.append_child("channel")
        channel.append_child_value("label", label)
        channel.append_child_value("unit", "millimeters")
    outlet = pylsl.StreamOutlet(info)
    command = [sys.executable, "-m", "phase_rl.stream", "source=lsl", f"lsl.name={name}", "lsl.timeout_s=60",
               f"calibration.samples={CALIBRATION}", f"max_samples={total}", f"backend={backend}"]  # fmt: skip
    result = {}

    def replay():
        start = time.perf_counter() + 0.1
        for i, row in enumerate(values):
            delay = start + i / RATE - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            outlet.push_sample(row.tolist(), pylsl.local_clock())

    def run_once():
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            found = pylsl.resolve_byprop("name", f"{name}_phase", 1, 60.0)
            assert found, "no phase outlet"
            inlet = pylsl.StreamInlet(found[0])
            inlet.open_stream(timeout=10)
            assert outlet.wait_for_consumers(60)
            pusher = threading.Thread(target=replay)
            pusher.start()
            phases, lags = [], []
            deadline = time.monotonic() + SECONDS + 30
            while len(lags) < total and time.monotonic() < deadline:
                chunk, stamps = inlet.pull_chunk(timeout=0.5, max_samples=1024, min_samples=1)
                now = pylsl.local_clock()
                phases += chunk
                lags += [now - s for s in stamps]
            pusher.join()
            _, stderr = process.communicate(timeout=30)
        finally:
            process.kill()
        result.update(phases=np.asarray(phases), lags=np.asarray(lags), stderr=stderr)

    load_before = os.getloadavg()[0]
    benchmark.pedantic(run_once, rounds=1, iterations=1)
    load = f"load average {load_before:.1f} -> {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    summary = result["stderr"].strip().splitlines()[-1]
    print("\n" + summary)
    match = re.search(r"added latency median ([\d.]+) ms, p99 ([\d.]+) ms.*largest backlog (\d+) samples", summary)
    assert match, summary
    median, p99, backlog = float(match[1]), float(match[2]), int(match[3])
    timed = np.isfinite(result["phases"]).all(1) if len(result["phases"]) else np.zeros(0, bool)
    lags = result["lags"][timed] * 1e3
    e2e_median, e2e_p99 = np.percentile(lags, [50, 99])
    first, last = np.median(lags[:200]), np.median(lags[-200:])
    # keeping up: every sample came back and the lag at the end is still under one period
    # (a loop slower than the input falls behind by (cost - period) per sample: seconds after 20 s)
    keeps_up = len(result["lags"]) == total and last < 1e3 / RATE
    benchmark.extra_info.update(
        added_median_ms=median, added_p99_ms=p99, e2e_median_ms=e2e_median, e2e_p99_ms=e2e_p99,
        largest_backlog=backlog, received=len(result["lags"]), keeps_up=keeps_up, load=load,
    )  # fmt: skip
    print(
        f"stream (backend={backend}), {N} markers at {RATE:g} Hz for {SECONDS} s: added latency (arrival -> push) median {median:.3f} ms, "
        f"p99 {p99:.3f} ms [target <= {TARGET_MS} ms: {'met' if median <= TARGET_MS else 'MISSED'} (median), "
        f"{'met' if p99 <= TARGET_MS else 'MISSED'} (p99)]; end to end (push -> phase received) median "
        f"{e2e_median:.3f} ms, p99 {e2e_p99:.3f} ms; first/last 2 s median {first:.3f}/{last:.3f} ms; "
        f"largest backlog {backlog}; {len(result['lags'])}/{total} samples back; keeps up: {keeps_up} ({load})"
    )
    assert keeps_up
