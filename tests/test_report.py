"""The report of docs/results.md (stage ``report``): its statistics, its decision rule, and the
whole command on tiny settings (slow)."""

import json

import numpy as np
import pytest
from helpers import composed

from phase_rl.evaluation.report.regimes import decide
from phase_rl.evaluation.statistics import cluster_bootstrap, cluster_means


def test_cluster_means_weigh_participants_not_trajectories():
    values = np.array([1.0, 1.0, 1.0, 1.0, 5.0, np.nan])
    means, names = cluster_means(values, ["a", "a", "a", "a", "b", "b"])
    assert names == ["a", "b"] and means.tolist() == [1.0, 5.0]
    summary = cluster_bootstrap(values, ["a", "a", "a", "a", "b", "b"], resamples=2000)
    assert summary["mean"] == 3.0 and summary["clusters"] == 2  # not the trajectory mean 1.8


def test_cluster_bootstrap_interval_covers_the_mean_and_flags_significance():
    rng = np.random.default_rng(0)
    clusters = [f"p{i // 4}" for i in range(96)]  # 24 participants x 4 trajectories
    shift = np.repeat(rng.normal(0.0, 0.01, 24), 4)
    null = cluster_bootstrap(shift + rng.normal(0.0, 0.001, 96), clusters, resamples=4000)
    assert null["low"] < null["mean"] < null["high"] and not null["significant"]
    effect = cluster_bootstrap(shift + 0.02, clusters, resamples=4000)
    assert effect["significant"] and effect["low"] > 0
    clustered = effect["high"] - effect["low"]
    naive = cluster_bootstrap(shift + 0.02, [str(i) for i in range(96)], resamples=4000)
    assert naive["high"] - naive["low"] < clustered  # trajectories of a participant are not independent


def regime(dqn: dict, low: dict) -> dict:
    return {"groups": {g: {"paper_distance": dqn[g], "dqn_minus_fixed": {"low": low[g]}} for g in dqn}}


def test_the_ring_stays_unless_another_regime_is_closer_and_its_dqn_beats_the_fixed_agent():
    ring = regime({"group1": 0.1, "group2": 0.1}, {"group1": 0.01, "group2": 0.01})
    closer_but_useless = regime({"group1": 0.01, "group2": 0.02}, {"group1": 0.01, "group2": -0.01})
    assert decide({"ring": ring, "complete": closer_but_useless})["default"] == "ring"
    closer_in_one = regime({"group1": 0.01, "group2": 0.2}, {"group1": 0.01, "group2": 0.01})
    assert decide({"ring": ring, "complete": closer_in_one})["default"] == "ring"
    better = regime({"group1": 0.01, "group2": 0.02}, {"group1": 0.01, "group2": 0.02})
    assert decide({"ring": ring, "complete": better})["default"] == "complete"


TINY = [
    "+experiment=report", "data=tiny", "progress=false",
    "trainer.report.estimators.max_trajectories=2",
    "trainer.report.estimators.test_data.groups=1", "trainer.report.estimators.test_data.trials=1",
    "trainer.report.estimators.ood.participants=2", "trainer.report.estimators.ood.trials=1",
    "trainer.report.estimators.ood.duration_s=12",
    "trainer.report.estimators.grids.phase_portrait.amplitude_window_s=[8.0]",
    "trainer.report.estimators.grids.phase_portrait.smoothing_hz=[null,0.8]",
    "trainer.report.estimators.grids.phase_portrait.cycles=[2.0]",
    "trainer.report.estimators.grids.echt.window_s=[2.0]", "trainer.report.estimators.grids.echt.bandwidth=[8.0]",
    "trainer.report.estimators.grids.echt.cycles=[1.0]",
    "trainer.report.estimators.grids.afo.coupling=[10.0]", "trainer.report.estimators.grids.afo.frequency_gain=[5.0]",
    "trainer.report.estimators.grids.afo.amplitude_window_s=[20.0]",
    "trainer.report.estimators.buffer_samples=[3,200]", "trainer.report.estimators.buffer_score_from_s=5",
    "trainer.report.estimators.resamples=100",
    "trainer.report.groups=[group1]",
    "trainer.report.closed_loop.seeds=[6000]", "trainer.report.closed_loop.trials=2",
    "trainer.report.closed_loop.duration_s=2", "trainer.report.closed_loop.paper_trials=2",
    "trainer.report.closed_loop.spread_agents={group1:[dqn_group1.pt]}",
    "trainer.report.control.gains=[2.0,4.0]", "trainer.report.control.taus_s=[0.5]",
    "trainer.report.control.validation_seeds=[4000]", "trainer.report.control.validation_trials=2",
    "trainer.report.regimes.seeds=[4000]", "trainer.report.regimes.trials=2",
    "trainer.report.replay_groups=[1]", "trainer.agent_replay.duration_s=12", "trainer.agent_replay.calibration_samples=100",
    "trainer.report.regimes.regimes.complete_k7.agents.group1=dqn_group1.pt",  # any agent: the table's code
    "trainer.report.regimes.regimes.complete_k56.agents.group1=dqn_group1.pt",
]


@pytest.mark.slow
def test_the_report_command_writes_every_table_on_tiny_settings(tmp_path):
    from phase_rl.train import run_stages

    cfg = composed(*TINY, f"trainer.report.dir={tmp_path / 'report'}")
    run_stages(cfg, tmp_path / "run")
    folder = tmp_path / "report"
    report = (folder / "report.md").read_text()
    for title in ("Estimator baselines tuned on val", "Phase estimation", "Closed loop", "Control baselines",
                  "Kuramoto regime", "The agent in replayed groups"):
        assert f"## {title}" in report
    estimators = json.loads((folder / "estimators.json").read_text())
    assert set(estimators["sets"]) == {"val", "dev", "test", "ood"}
    assert set(estimators["buffers"]) == {"3", "200"}
    tuning = json.loads((folder / "tuning.json").read_text())["baselines"]
    assert len(tuning["phase_portrait"]["points"]) == 2
    loop = json.loads((folder / "closed_loop.json").read_text())["groups"]["group1"]
    assert len(loop["shipped"]["cells"]) == 2 * 2 * 2  # arms x motions x noise levels
    assert loop["spread"]["estimated_phase|strokes|1"]["agents"] == 2
    assert len(loop["shipped"]["cells"]["phase_portrait|ellipse|0.1"]["r_trials"]) == 2
    control = json.loads((folder / "control.json").read_text())["groups"]["group1"]
    assert control["tuning"]["chosen"]["gain"] in (2.0, 4.0) and set(control["baselines"]) >= {"fixed", "phase_locking"}
    regimes = json.loads((folder / "regimes.json").read_text())
    assert set(regimes["regimes"]) == {"ring", "complete_k7", "complete_k56"}
    assert regimes["decision"]["default"] in regimes["regimes"]
    assert json.loads((folder / "closed_loop.json").read_text())["provenance"]["commit"]
    replay = json.loads((folder / "agent_replay.json").read_text())
    assert replay["phase_locking"]["gain"] == control["tuning"]["chosen"]["gain"]  # the control part's tuning
    assert replay["groups"] >= 1 and not replay["participants_react"]


def test_the_loop_needs_the_tuning_part_first(tmp_path):
    from phase_rl.errors import PhaseRLError
    from phase_rl.train import run_stages

    cfg = composed(*TINY, "trainer.report.parts=[closed_loop]", f"trainer.report.dir={tmp_path}")
    with pytest.raises(PhaseRLError, match="tuning.json is missing"):
        run_stages(cfg, tmp_path / "run")
