"""Latency of online phase estimation and of one closed-loop decision, one thread.

Run: python -m pytest tests/benchmarks -m benchmark
Floors (issues): ``OnlinePhaseEstimator.step`` for 8 trajectories <= 100 us median, and the
default step (``backend=auto``) <= 3x a bare ``LSTMCell`` step measured in the same test;
one decision (synthesis + calibration + estimator + DQN, B = 1, M = 8) <= 200 us median (the
TorchRL chain and the actor as they are, and fused into one graph by ``CompiledDecision``);
env with the full chain, B = 256, M = 8, >= 1e5 oscillator-steps/s.
Baseline measured in the same run: one bare ``torch.nn.LSTMCell`` step of the same size
(the floor any LSTM estimator pays).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.online import OnlinePhaseEstimator

pytestmark = pytest.mark.benchmark
N = 8


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


def _median_us(benchmark) -> float:
    median = benchmark.stats.stats.median * 1e6
    benchmark.extra_info["median_us"] = median
    return median


def test_bare_lstm_cell_step(benchmark):
    cell = torch.nn.LSTMCell(6, TrainedEstimator.load().config.hidden_size)
    x, h, c = torch.randn(N, 6), torch.zeros(N, cell.hidden_size), torch.zeros(N, cell.hidden_size)
    with torch.no_grad():
        benchmark(cell, x, (h, c))
    print(f"\nbare LSTMCell step, {N} rows: {_median_us(benchmark):.1f} us median")


def _warmed_up(online: OnlinePhaseEstimator):
    """Reset ``online`` to N oscillating markers, step past its warm-up; the samples that follow."""
    online.reset(N)
    rng = np.random.default_rng(0)
    t = np.arange(400) / 100
    positions = 0.1 * np.cos(2 * np.pi * 0.8 * t)[:, None, None] * np.ones((1, N, 3)) + rng.normal(0, 1e-3, (400, N, 3))
    for sample in positions[:100]:
        online.step(sample)
    return iter(np.tile(positions[100:], (200, 1, 1)))


def test_default_step_against_a_bare_lstm_cell(benchmark):
    """Issue 29: ``OnlinePhaseEstimator.step`` with no option (``backend=auto``: the compiled step
    where a C++ compiler is present) <= 3x a bare ``torch.nn.LSTMCell`` step of the same size for
    8 markers, both timed in this test, in interleaved blocks so that the host's load hits both."""
    import time

    online = OnlinePhaseEstimator.from_checkpoint(calibration_samples=20)
    samples = _warmed_up(online)  # (the compiled step is loaded or compiled here)
    cell = torch.nn.LSTMCell(6, online.estimator.config.hidden_size)
    x, h, c = torch.randn(N, 6), torch.zeros(N, cell.hidden_size), torch.zeros(N, cell.hidden_size)

    def per_call_us(call, calls=300) -> np.ndarray:
        times = np.empty(calls)
        for i in range(calls):
            start = time.perf_counter()
            call()
            times[i] = time.perf_counter() - start
        return times * 1e6

    measured = {}

    def run_once():
        steps, cells = [], []
        with torch.no_grad():
            for _ in range(10):
                steps.append(per_call_us(lambda: online.step(next(samples))))
                cells.append(per_call_us(lambda: cell(x, (h, c))))
        measured.update(step=np.median(np.concatenate(steps)), cell=np.median(np.concatenate(cells)))

    benchmark.pedantic(run_once, rounds=1, iterations=1)
    ratio = measured["step"] / measured["cell"]
    benchmark.extra_info.update(step_median_us=measured["step"], cell_median_us=measured["cell"], ratio=ratio,
                                backend=online.backend)
    print(f"\ndefault OnlinePhaseEstimator.step (backend={online.backend}), {N} markers: {measured['step']:.1f} us median; "
          f"bare LSTMCell step: {measured['cell']:.1f} us; ratio {ratio:.2f} (target <= 3)")
    if online.backend == "compile":
        assert ratio <= 3.0


@pytest.mark.parametrize("streaming", [True, False], ids=["shipped-streaming", "window-of-10"])
def test_online_step_8_trajectories(benchmark, streaming):
    estimator = TrainedEstimator.load()
    if estimator.config.streaming != streaming:
        estimator = TrainedEstimator(
            type(estimator.config)(**{**estimator.config.__dict__, "streaming": streaming}), estimator.normaliser, estimator.rate
        ).eval()
    online = OnlinePhaseEstimator(estimator, calibration_samples=20, backend="torch")
    samples = _warmed_up(online)
    benchmark(lambda: online.step(next(samples)))
    median = _median_us(benchmark)
    print(f"\nOnlinePhaseEstimator.step (eager), {N} trajectories, streaming={streaming}: {median:.1f} us median")


@pytest.mark.parametrize("backend", ["compile", "onnxruntime"])
def test_online_step_8_trajectories_fast_backend(benchmark, backend):
    if backend == "onnxruntime":
        pytest.importorskip("onnxruntime")
    online = OnlinePhaseEstimator.from_checkpoint(calibration_samples=20, backend=backend)
    samples = _warmed_up(online)  # (its reset compiles the compile backend, outside the timing)
    benchmark(lambda: online.step(next(samples)))
    median = _median_us(benchmark)
    p99 = _p99_us(benchmark)
    print(f"\nOnlinePhaseEstimator.step, {N} trajectories, backend={backend}: {median:.1f} us median, {p99:.1f} us p99")


def _p99_us(benchmark) -> float:
    p99 = float(np.percentile(benchmark.stats.stats.data, 99)) * 1e6
    benchmark.extra_info["p99_us"] = p99
    return p99


def _closed_loop_env(batch: int, backend: str = "torch"):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import phase_rl.config  # noqa: F401
    from phase_rl.config import CONF_DIR
    from phase_rl.factories import make_env

    GlobalHydra.instance().clear()
    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["transforms=estimated_phase", "data=tiny", "transforms.motion.reference=test:0",
                                           f"transforms.backend={backend}"])
    return cfg, make_env(cfg, batch_size=[batch])


BACKENDS = ["torch", "compile", "onnxruntime"]


def _warmed_up_decision(backend: str):
    """The env (B = 1, M = 8) with the estimated-phase chain past its warm-up, and the shipped
    group-1 agent."""
    from phase_rl.modules.qnet import load_agent, shipped_checkpoint

    if backend == "onnxruntime":
        pytest.importorskip("onnxruntime")
    cfg, env = _closed_loop_env(1, backend)
    actor = load_agent(shipped_checkpoint("group1"), actions=cfg.env.actions)
    td = env.reset()
    for _ in range(20):
        td = env.rand_step(td)["next"]
    return env, actor, td


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_decision_b1_m8(benchmark, backend):
    """The issue's decision: a new sample of the 8 oscillators' phases -> synthesis ->
    calibration -> estimator -> sync observation -> DQN -> action (the transform chain and
    the policy; the Kuramoto integration that makes the next sample is not in it)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env, actor, td = _warmed_up_decision(backend)
    sample = td.select(*env.base_env.observation_spec.keys())

    def decision():
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            return actor(env.transform(sample.copy()))

    benchmark(decision)
    median, p99 = _median_us(benchmark), _p99_us(benchmark)
    print(f"\none decision (synthesis + calibration + LSTM + DQN), B=1, M=8, backend={backend}: "
          f"{median:.1f} us median, {p99:.1f} us p99")


def test_one_decision_b1_m8_compiled_graph(benchmark):
    """The same decision through ``CompiledDecision``: the chain and the policy fused into one
    AOTInductor graph (its compilation happens in the warm-up, outside the timing)."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from phase_rl.transforms.decision import CompiledDecision

    env, actor, td = _warmed_up_decision("compile")
    decision = CompiledDecision(env, actor)
    sample = td.select(*env.base_env.observation_spec.keys())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        decision(sample)
        benchmark(decision, sample)
    median, p99 = _median_us(benchmark), _p99_us(benchmark)
    print(f"\none decision as one compiled graph, B=1, M=8: {median:.1f} us median, {p99:.1f} us p99")


@pytest.mark.parametrize("backend", BACKENDS)
def test_env_step_with_decision_b1_m8(benchmark, backend):
    """The same decision inside ``env.step``: plus the Kuramoto integration and TorchRL's step."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env, actor, td = _warmed_up_decision(backend)

    def decision():
        nonlocal td
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = env.step(actor(td))["next"]

    benchmark(decision)
    median, p99 = _median_us(benchmark), _p99_us(benchmark)
    print(f"\nenv step + decision, B=1, M=8, backend={backend}: {median:.1f} us median, {p99:.1f} us p99")


def test_env_with_full_chain_b256(benchmark):
    cfg, env = _closed_loop_env(256)
    td = env.reset()
    action = TensorDict({"action": torch.zeros(256, dtype=torch.long)}, batch_size=[256])

    def step():
        nonlocal td
        td = env.step(td.update(action))["next"]

    benchmark(step)
    rate = 256 * 8 / benchmark.stats.stats.mean
    benchmark.extra_info["oscillator_steps_per_s"] = rate
    print(f"\nenv + full chain, B=256, M=8: {rate:.3g} oscillator-steps/s")


def test_compiled_first_step_on_a_warm_cache(tmp_path, monkeypatch):
    """Issue 29: with the compiled package cached on disk, the first step after a ``reset`` of a
    new compile-backend estimator takes <= 1 s (instead of the 10-30 s of compiling); the
    baseline is the cold first step of the same run, which compiles and fills the cache."""
    import shutil
    import time

    if not (shutil.which("c++") or shutil.which("g++")):
        pytest.skip("backend=compile needs a C++ compiler")
    monkeypatch.setenv("PHASE_RL_CACHE", str(tmp_path))
    sample = np.random.default_rng(0).normal(0.0, 0.1, (N, 3))

    def first_step_seconds() -> float:
        start = time.perf_counter()
        estimator = OnlinePhaseEstimator.from_checkpoint(backend="compile")
        estimator.reset(N)
        estimator.step(sample)
        return time.perf_counter() - start

    cold, warm = first_step_seconds(), first_step_seconds()
    print(f"\ncompile backend, {N} markers: first step {cold:.2f} s cold (compiles), {warm:.3f} s on the warm cache")
    assert warm <= 1.0 and warm < cold
