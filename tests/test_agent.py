"""`python -m phase_rl.agent` and its loop: the trained env's dynamics, the safe behaviour, the
output columns, one-line errors, and the `agent_replay` stage on a tiny group."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import composed

from phase_rl import agent
from phase_rl.envs.kuramoto import KuramotoEnv
from phase_rl.errors import PhaseRLError
from phase_rl.evaluation.agent_loop import (
    COLUMNS,
    AgentController,
    AgentSettings,
    ModelRateResampler,
    TrainedAgent,
    agent_env,
)
from phase_rl.signal.circular import wrap
from phase_rl.train import run_stages

DATA = Path(__file__).resolve().parent / "data"
GROUP = DATA / "coupled_group_7.csv"  # python -c "from phase_rl.evaluation.agent_replay import write_sample_group; write_sample_group('tests/data/coupled_group_7.csv')"
NEXUS = DATA / "vicon_nexus_trajectories.csv"


@pytest.fixture(scope="module")
def trained():
    return TrainedAgent.load()


def locked_group(samples: int, n: int, omega: float = 4.0, spread: float = 0.2, seed: int = 0) -> np.ndarray:
    """Phases ``[T, n]`` of a group moving together at ``omega`` rad/s, 100 Hz."""
    rng = np.random.default_rng(seed)
    t = np.arange(samples)[:, None] / 100.0
    return np.asarray(wrap(torch.as_tensor(omega * t + rng.normal(0, spread, n))))


def test_the_agent_runs_the_trained_envs_dynamics(trained):
    """dt, decisions, actions and bounds are the checkpoint's env's; the uncoupled agent's step is
    what the env's integrator gives its agent row, the kuramoto agent's is the env's coupled one."""
    controller = AgentController(trained, 7, AgentSettings(policy="fixed", default_frequency=4.0))
    env = controller.env
    assert (env.dt, env.samples_per_decision, env.action_values) == (
        trained.env_config["dt"], round(trained.env_config["control_period"] / trained.env_config["dt"]), trained.env_config["actions"])
    phases = locked_group(1, 7)[0]
    integrated = env.integrate(torch.as_tensor(np.append(phases, 0.0))[None], torch.zeros(1, 8).index_fill_(1, torch.tensor([7]), 4.0))
    controller.step(phases, np.ones(7, bool))
    assert controller.phase == pytest.approx(float(integrated[0, 7]), abs=1e-12)
    coupled = AgentController(trained, 7, AgentSettings(policy="kuramoto", default_frequency=4.0))
    reference = agent_env(trained, 7, 4.0, coupled=True)
    assert isinstance(reference, KuramotoEnv) and reference.agent_coupled
    omega = torch.zeros(1, 8, dtype=torch.float64)
    omega[0, 7] = 4.0
    want = reference.integrate(torch.as_tensor(np.append(phases, 0.0))[None], omega)[0, 7]
    coupled.step(phases, np.ones(7, bool))
    assert coupled.phase == pytest.approx(float(want), abs=1e-12) and abs(coupled.phase - controller.phase) > 1e-6


@pytest.mark.parametrize("n", [2, 7])
def test_decisions_are_bounded_and_start_once_every_participant_has_a_phase(trained, n):
    settings = AgentSettings(policy="dqn", default_frequency=3.0)
    controller = AgentController(trained, n, settings)
    phases = locked_group(400, n)
    phases[:50] = np.nan  # warm-up: no estimate yet
    phases[50:80, 0] = np.nan  # one participant's estimate comes later
    out = [controller.step(p, np.isfinite(p)) for p in phases]
    frequency = np.array([s.frequency for s in out])
    assert all(s.default and math.isnan(s.r) for s in out[:50])
    assert (frequency[:80] == 3.0).all() and all(s.default for s in out[:80])
    assert not any(s.default for s in out[80:]) and all(math.isfinite(s.r) for s in out[80:])
    changes = np.flatnonzero(np.diff(frequency)) + 1
    assert len(changes) > 0 and (changes % controller.env.samples_per_decision == 0).all()
    assert np.abs(np.diff(frequency)).max() <= max(abs(a) for a in trained.env_config["actions"]) + 1e-9
    assert frequency.min() >= trained.env_config["omega_min"] and frequency.max() <= trained.env_config["omega_max"]


def test_a_lost_participant_leaves_r_and_a_lost_group_falls_back_to_the_default(trained):
    warnings = []
    settings = AgentSettings(policy="phase_locking", default_frequency=3.0, lost_after_s=0.5, min_participants=2)
    controller = AgentController(trained, 3, settings, warn=lambda sample, text: warnings.append((sample, text)))
    phases = locked_group(600, 3, spread=0.05)
    phases[:, 2] = wrap(torch.as_tensor(phases[:, 2] + math.pi)).numpy()  # out of phase with the others
    measured = np.ones_like(phases, dtype=bool)
    measured[200:400, 2] = False  # extrapolated for 2 s: gone after 0.5 s, back at 400
    measured[450:, 1:] = False  # two of three gone: the group is lost
    out = [controller.step(p, m) for p, m in zip(phases, measured)]
    assert out[300].r_without_agent > 0.99 > out[150].r_without_agent > out[240].r_without_agent - 1e-9  # left after 0.5 s
    assert out[420].r_without_agent < 0.7  # and came back
    assert out[300].measured == 2
    texts = [text for _, text in warnings]
    assert any("participant 3 lost" in t for t in texts) and any("participant 3 is back" in t for t in texts)
    assert any(t.startswith("group lost") for t in texts)
    lost = [s for s in out[520:]]
    assert all(s.default and s.frequency == 3.0 for s in lost)


def test_the_resampler_interpolates_on_the_estimators_grid_and_refuses_slower_input():
    resampler = ModelRateResampler(250.0, 100.0)
    ramp = np.arange(250 * 2, dtype=float)[:, None, None] / 250.0 * np.ones((1, 2, 3))  # value = t
    out = np.concatenate([np.asarray(resampler.push(x)).reshape(-1, 2, 3) for x in ramp])
    np.testing.assert_allclose(out[:, 0, 0], np.arange(len(out)) / 100.0, atol=1e-12)
    assert len(out) == 200
    assert ModelRateResampler(100.5, 100.0).passthrough
    with pytest.raises(PhaseRLError, match="below the estimator's 100 Hz"):
        ModelRateResampler(50.0, 100.0)


def _one_error_line(capsys, argv, *words):
    assert agent.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    for word in words:
        assert word in err[0], err[0]


def test_bad_input_is_one_line(capsys, tmp_path):
    estimator = Path(agent.__file__).parent / "checkpoints" / "estimator.pt"
    _one_error_line(capsys, ["source=file"], "needs input=")
    _one_error_line(capsys, ["source=file", f"input={GROUP}", "policy=greedy"], "policy=greedy")
    _one_error_line(capsys, ["source=file", f"input={GROUP}", f"checkpoint={estimator}", f"output={tmp_path / 'a.csv'}"],
                    "not a phase_rl DQN checkpoint")
    _one_error_line(capsys, ["source=file", f"input={GROUP}", "markers=[P1,P9]"], "P9")
    _one_error_line(capsys, ["source=file", f"input={NEXUS}", "markers=[HAN1]"], "group of >= 2")
    lines = "".join(f"{k * 0.02:.2f},{math.cos(k / 5):.4f},0,0,{math.sin(k / 5):.4f},0,0\n" for k in range(20))
    sys.stdin, stdin = __import__("io").StringIO(lines), sys.stdin
    try:
        _one_error_line(capsys, ["source=stdin"], "50 Hz", "estimator runs at 100 Hz")
    finally:
        sys.stdin = stdin
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_file_replay_writes_the_columns(tmp_path, capsys):
    output = tmp_path / "agent.csv"
    assert agent.main(["source=file", f"input={GROUP}", f"output={output}", "max_samples=260", "backend=torch"]) == 0
    err = capsys.readouterr().err
    assert "agent: 260 samples x 7 participants" in err and "trained with M = 8, here M = 8" in err
    with output.open() as handle:
        rows = list(csv.reader(handle))
    assert tuple(rows[0]) == COLUMNS and len(rows) == 261
    values = np.array(rows[1:], dtype=float)
    warmup = 200 + 10 - 1  # calibration buffer + window
    assert np.isnan(values[:warmup, 6]).all() and (values[:warmup, 8] == 0).all()
    assert np.isfinite(values[warmup:, 6:8]).all() and (values[warmup:, 8] > 0).all()
    assert np.isfinite(values[:, 1:6]).all()  # the agent itself moves from the first sample
    np.testing.assert_allclose(values[:, 0], np.arange(260) / 100.0, atol=1e-9)
    np.testing.assert_allclose(values[:, 3], 0.1 * np.cos(values[:, 1]), atol=2e-6)  # motion from its phase


def test_the_replay_table_reports_the_dqns_paired_differences():
    from phase_rl.evaluation.agent_replay import replay_table, summarise

    r = {"dqn": [0.9, 0.8, 0.85], "fixed": [0.79, 0.71, 0.74], "phase_locking": [0.95, 0.86, 0.9]}
    entries = {f"g{i}": {"r_without_agent": 0.9, **{p: {"r_mean": r[p][i], "phase_error_estimated": 0.1,
               "phase_error_true": 0.1, "default_share": 0.0} for p in r}} for i in range(3)}
    summary = summarise(entries, list(r))
    for other in ("fixed", "phase_locking"):  # dqn − baseline, paired over the groups
        assert summary["paired"][other]["mean"] == pytest.approx(np.mean(np.subtract(r["dqn"], r[other])))
    assert summary["paired"]["fixed"]["low"] > 0 > summary["paired"]["phase_locking"]["high"]
    table = replay_table(summary, list(r), 3)
    fixed = f"| fixed | {np.mean(r['fixed']):.4f} ± {np.std(r['fixed']):.4f} |"
    assert fixed in table and f"{summary['paired']['fixed']['mean']:+.4f} (" in table and "do not react" in table


@pytest.mark.slow  # 6-20 s on a shared 2-core machine
def test_agent_replay_stage_on_a_tiny_group(tmp_path):
    cfg = composed("+experiment=agent_replay", "data.synthetic.groups=1", "data.synthetic.participants=2",
                   "data.synthetic.trials=2", "data.synthetic.duration_s=[5,5]", "trainer.agent_replay.groups=[1]",
                   "trainer.agent_replay.calibration_samples=50", "trainer.agent_replay.figure=false",
                   f"data.cache_dir={tmp_path / 'cache'}")
    run_stages(cfg, tmp_path)
    results = json.loads((tmp_path / "results.json").read_text())["agent_replay"]
    summary = results["summary"]
    assert set(results["groups"]) == {"g1_coupled_t1", "g1_coupled_t2"}
    for policy in ("dqn", "fixed", "kuramoto", "phase_locking"):
        assert 0 < summary[policy]["r"]["mean"] <= 1 and len(summary[policy]["r_groups"]) == 2
    paired = summary["paired"]["fixed"]
    assert paired["mean"] == pytest.approx(np.mean(summary["dqn"]["r_groups"]) - np.mean(summary["fixed"]["r_groups"]))
    assert results["participants_react"] is False
    assert "| phase_locking |" in (tmp_path / "agent_replay.md").read_text()
    assert not (tmp_path / "figures").exists()  # the figure: tests/test_agent.py::test_agent_replay_figure (slow)


@pytest.mark.slow
def test_the_shipped_sample_is_regenerated_bit_for_bit(tmp_path):
    from phase_rl.evaluation.agent_replay import write_sample_group

    assert write_sample_group(tmp_path / "group.csv").read_bytes() == GROUP.read_bytes()


@pytest.mark.slow
def test_the_command_of_the_issue_on_the_shipped_sample(tmp_path):
    output = tmp_path / "agent.csv"
    result = subprocess.run([sys.executable, "-m", "phase_rl.agent", "source=file", f"input={GROUP}", f"output={output}"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert "stopped: end of recording" in result.stderr.strip().splitlines()[-1]
    rows = output.read_text().splitlines()
    assert rows[0] == ",".join(COLUMNS) and len(rows) == 3001


@pytest.mark.slow
def test_agent_replay_figure(tmp_path):
    cfg = composed("+experiment=agent_replay", "data.synthetic.groups=1", "data.synthetic.participants=3",
                   "data.synthetic.trials=1", "data.synthetic.duration_s=[6,6]", "trainer.agent_replay.groups=[1]",
                   f"data.cache_dir={tmp_path / 'cache'}")
    run_stages(cfg, tmp_path)
    assert (tmp_path / "figures" / "agent_replay.png").stat().st_size > 10_000
