"""Env throughput, B = 1024 envs x M = 8 oscillators, no transforms, one thread.

Run: python -m pytest tests/benchmarks -m benchmark
Floor: >= 1e6 oscillator-steps per second (env._step and env.step). ``env.rollout``
adds TorchRL's per-step bookkeeping (step_mdp, stacking); it is measured and reported.
"""

from __future__ import annotations

import pytest
import torch

from phase_rl.envs import KuramotoEnv

B, M = 1024, 8
ROLLOUT_STEPS = 100
FLOOR = 1e6  # oscillator-steps per second

pytestmark = pytest.mark.benchmark


@pytest.fixture
def env():
    torch.set_num_threads(1)
    return KuramotoEnv(
        natural_frequencies=[4.2568, 4.3143, 4.6691, 4.2951, 4.3623, 2.9433, 4.2184],
        coupling=1.25 / 7,
        batch_size=[B],
        seed=0,
    )


def _report(benchmark, steps_per_call: int, label: str) -> float:
    rate = B * M * steps_per_call / benchmark.stats.stats.mean
    benchmark.extra_info["oscillator_steps_per_s"] = rate
    print(f"\n{label}: {rate / 1e6:.2f} M oscillator-steps/s ({benchmark.stats.stats.mean * 1e3 / steps_per_call:.3f} ms/step)")
    return rate


@pytest.mark.parametrize("integrator", ["rk4", "euler"])
def test_raw_step(benchmark, env, integrator):
    env.integrator = integrator
    td = env.reset()
    td["action"] = env.action_spec.rand()
    benchmark(env._step, td)
    assert _report(benchmark, 1, f"env._step ({integrator})") >= FLOOR


def test_step(benchmark, env):
    td = env.reset()
    td["action"] = env.action_spec.rand()
    benchmark(env.step, td)
    assert _report(benchmark, 1, "env.step (rk4)") >= FLOOR


def test_rollout(benchmark, env):
    benchmark.pedantic(env.rollout, args=(ROLLOUT_STEPS,), kwargs={"break_when_any_done": False}, rounds=5,
                       warmup_rounds=1)
    rate = _report(benchmark, ROLLOUT_STEPS, f"env.rollout({ROLLOUT_STEPS}) (rk4, random actions)")
    assert rate >= FLOOR
