"""Added latency of the agent loop (a sample's arrival -> the agent's row out) for 7 participants,
at 100 Hz and at 250 Hz input (resampled online to the estimator's 100 Hz), eager (torch) and
compiled (AOTInductor; needs a C++ compiler) estimator backends, one torch thread, beside the
estimator-only stream (``PhaseStream``: select + scale + step) on the same samples in the same run.

Run: python -m pytest tests/benchmarks/test_agent_latency.py -m benchmark -s
Target (issue 30): at 7 participants, 100 Hz, the compiled path's p99 added latency <= 2 ms on an
idle 2-core machine. Each call is paced at the input's period (as a live stream calls it: caches
are cold after each pause), and the policy is the DQN (a decision every 10 estimator samples:
the p99 is a decision's). On a shared machine the numbers are noisy: the summary prints the load.
"""

from __future__ import annotations

import os
import shutil
import time

import numpy as np
import pytest
import torch

from phase_rl.evaluation.agent_loop import (
    AgentLoop,
    AgentSettings,
    ModelRateResampler,
    TrainedAgent,
)
from phase_rl.serving.inputs import PhaseStream, channel_layout
from phase_rl.serving.online import OnlinePhaseEstimator

pytestmark = pytest.mark.benchmark
N = 7
CALIBRATION = 20  # a short warm-up, so that almost every call is timed past it
TARGET_MS = 2.0


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


def mocap_mm(samples: int, rate: float) -> np.ndarray:
    """N participants moving together at about 0.7 Hz, ``[T, 3 N]`` millimetres at ``rate``."""
    rng = np.random.default_rng(0)
    t = np.arange(samples) / rate
    columns = []
    for k in range(N):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        phase = 2 * np.pi * 0.7 * t + rng.normal(0, 0.2)
        columns.append(rng.uniform(-1000, 1000, 3) + rng.uniform(50, 150) * np.cos(phase)[:, None] * axis
                       + rng.normal(0, 1, (samples, 3)))
    return np.concatenate(columns, 1)


def _backend_or_skip(backend: str) -> None:
    if backend == "compile" and not (shutil.which("c++") or shutil.which("g++")):
        pytest.skip("backend=compile needs a C++ compiler")


def _bodies(backend: str, rate: float):
    """The two loop bodies on fresh estimators past their warm-up: the estimator-only stream
    (resampled like the agent's input) and the agent's, each ``body(row)`` for one input sample."""
    layout = channel_layout("bench", 3 * N, [f"P{k + 1}_{a}" for k in range(N) for a in "XYZ"], ["mm"] * 3 * N)
    trained = TrainedAgent.load()
    stream = PhaseStream(OnlinePhaseEstimator.from_checkpoint(calibration_samples=CALIBRATION, backend=backend), layout)
    resampler = ModelRateResampler(rate, stream.online.rate)
    loop = AgentLoop(PhaseStream(OnlinePhaseEstimator.from_checkpoint(calibration_samples=CALIBRATION, backend=backend), layout),
                     trained, AgentSettings(policy="dqn"), rate)

    def stream_body(row):
        for sample in resampler.push(stream.positions(row)):
            stream.step(sample, 0.0)

    def agent_body(row):
        loop.step(loop.stream.positions(row), 0.0)

    values = mocap_mm(int(60 * rate), rate)
    for row in values[: int(3 * rate)]:  # past the warm-up (and the group's first estimate)
        stream_body(row)
        agent_body(row)
    return stream_body, agent_body, iter(np.tile(values[int(3 * rate):], (3, 1)))


def _paced(body, rows, rate: float, rounds: int) -> np.ndarray:
    """Seconds per call of ``body``, one call per input period."""
    times = np.empty(rounds)
    next_at = time.perf_counter()
    for i in range(rounds):
        next_at += 1.0 / rate
        delay = next_at - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        row = next(rows)
        start = time.perf_counter()
        body(row)
        times[i] = time.perf_counter() - start
    return times


@pytest.mark.parametrize("rate", [100.0, 250.0])
@pytest.mark.parametrize("backend", ["torch", "compile"])
def test_agent_added_latency(benchmark, backend, rate):
    _backend_or_skip(backend)
    stream_body, agent_body, rows = _bodies(backend, rate)
    rounds = int(12 * rate)
    load_before = os.getloadavg()[0]
    measured = {}

    def run_once():  # interleaved in blocks, so that the load of the machine hits both alike
        stream_times, agent_times = [], []
        for _ in range(6):
            stream_times.append(_paced(stream_body, rows, rate, rounds // 6))
            agent_times.append(_paced(agent_body, rows, rate, rounds // 6))
        measured.update(stream=np.concatenate(stream_times) * 1e3, agent=np.concatenate(agent_times) * 1e3)

    benchmark.pedantic(run_once, rounds=1, iterations=1)
    load = f"load average {load_before:.1f} -> {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores"
    (s_median, s_p99), (a_median, a_p99) = (np.percentile(measured[k], [50, 99]) for k in ("stream", "agent"))
    benchmark.extra_info.update(stream_median_ms=s_median, stream_p99_ms=s_p99, agent_median_ms=a_median,
                                agent_p99_ms=a_p99, ratio_median=a_median / s_median, load=load)
    verdict = "met" if a_p99 <= TARGET_MS else "MISSED"
    print(f"\n{N} participants at {rate:g} Hz, backend={backend}: estimator-only stream median {s_median:.3f} ms, "
          f"p99 {s_p99:.3f} ms; agent (stream + agent, DQN) median {a_median:.3f} ms, p99 {a_p99:.3f} ms "
          f"[p99 target <= {TARGET_MS} ms: {verdict}]; agent / stream median {a_median / s_median:.2f} ({load})")
    assert np.isfinite(measured["agent"]).all() and len(measured["agent"]) == rounds // 6 * 6
