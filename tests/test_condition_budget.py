"""The ``condition_budget`` stage (phase_rl/evaluation/condition_budget.py): conditions from the
tags, the stops' samples apart, paired differences; the stage and +experiment=estimator_wide and estimator_mixed on
tiny settings (slow)."""

import json

import numpy as np
import pytest
import torch
from helpers import composed

from phase_rl.data.trajectory import Trajectory
from phase_rl.errors import PhaseRLError
from phase_rl.evaluation import condition_budget as cb
from phase_rl.run import Run

WIDE_TINY = ("data=tiny", "data.synthetic.turn_dwell_probability=0.5", "data.synthetic.stop_probability=0.5",
             "data.synthetic.speed_change_probability=0.5", "data.synthetic.diagonal_probability=0.5",
             "data.synthetic.amplitude_m=[0.01,0.225]", "condition_budget.ood.participants=3",
             "condition_budget.ood.trials=2", "condition_budget.ood.duration_s=15.0", "condition_budget.resamples=200")


def _tagged(amplitude_mm_pp, stops=(), speed=1.0, diagonal=False, dwell=0.0, participant=1):
    extra = {"amplitude_mm_pp": amplitude_mm_pp, "frequency_hz": 0.8, "turn_dwell_s": dwell, "stops": [list(s) for s in stops],
             "speed_change": speed, "diagonal": diagonal, "axis": [1.0, 0.0, 0.0]}
    return Trajectory(positions=np.zeros((500, 3)), rate=100.0, group=1, participant=participant, source="synthetic", extra=extra)


def test_conditions_follow_the_tags_and_plain_is_none_of_the_nuisances():
    trajectories = [_tagged(20.0), _tagged(100.0, stops=[(100, 50)]), _tagged(400.0, speed=1.3, diagonal=True, dwell=0.5)]
    flags = cb.conditions(trajectories)
    assert flags["plain"]["plain"].tolist() == [True, False, False]
    assert [flags["amplitude"][name].tolist() for name in flags["amplitude"]] == [[True, False, False], [False, True, False],
                                                                                  [False, False, True]]
    assert flags["dwell at the turning points"]["long (>= 0.4 s)"].tolist() == [False, False, True]
    assert flags["stop"]["with a stop: moving samples"].tolist() == [False, True, False]
    assert flags["tempo"]["speed change"].tolist() == [False, False, True]
    assert flags["axis"]["diagonal"].tolist() == [False, False, True]
    assert "hesitations" not in flags  # a family only where every trajectory carries its tag


def test_untagged_trajectories_are_scored_as_a_whole_only():
    untagged = [Trajectory(positions=np.zeros((500, 3)), rate=100.0, group=1, participant=p, source="synthetic",
                           extra={"frequency_hz": 0.8}) for p in (1, 2)]
    assert set(cb.conditions(untagged)) == {"all", "frequency"}


def test_an_untagged_axis_is_diagonal_by_the_balance_of_its_components():
    assert cb.is_diagonal({"axis": [0.70, 0.66, 0.27]}) and not cb.is_diagonal({"axis": [0.9, 0.42, 0.1]})


def test_the_stops_samples_and_the_recovery_after_them_are_masked_apart():
    still, after = cb.stop_masks([_tagged(50.0, stops=[(100, 50)]), _tagged(50.0)], 500, 30)
    assert still[0].nonzero().ravel().tolist() == list(range(100, 150))
    assert after[0].nonzero().ravel().tolist() == list(range(150, 180))
    assert not still[1].any() and not after[1].any()


def test_a_cell_pairs_the_estimators_by_trajectory_and_clusters_by_participant():
    errors = {"a": np.array([0.1, 0.2, 0.3, 2.0]), "b": np.array([0.05, 0.15, 0.3, 0.1])}
    member = np.array([True, True, True, False])
    flips = {"a": np.array([False, False, False, True]), "b": np.zeros(4, dtype=bool)}
    cell = cb.score_cell(errors, member, ["p1", "p1", "p2", "p2"], 500, flips)
    assert cell["n_trajectories"] == 3 and cell["n_participants"] == 2
    assert cell["estimators"]["a"]["mean"] == pytest.approx((0.15 + 0.3) / 2)
    assert cell["minus_a"]["b"]["mean"] == pytest.approx((-0.05 + 0.0) / 2)
    assert cell["estimators"]["a"]["reversed"] == 0 and "minus_a" in cell and "b" in cell["minus_a"]
    reversed_cell = cb.score_cell(errors, np.ones(4, dtype=bool), ["p1", "p1", "p2", "p2"], 500, flips)
    assert reversed_cell["estimators"]["a"]["reversed"] == 1


def test_unknown_checkpoints_and_a_missing_trained_one_are_refused(tmp_path):
    cfg = composed("+experiment=condition_budget", "condition_budget.checkpoints=[shipped,nowhere.pt]")
    with pytest.raises(PhaseRLError, match="condition_budget.checkpoints: nowhere.pt"):
        cb.budget_checkpoints(cfg, Run(dir=tmp_path))
    cfg = composed("+experiment=condition_budget", "condition_budget.checkpoints=[trained]")
    with pytest.raises(PhaseRLError, match="'trained'"):
        cb.budget_checkpoints(cfg, Run(dir=tmp_path))
    assert cb.budget_checkpoints(composed("+experiment=condition_budget"), Run(dir=tmp_path)) == {"shipped": None}


def test_the_test_set_is_the_runs_test_split_and_needs_synthetic_tags(tmp_path):
    from phase_rl.data.dataset import load_dataset, split_dataset

    cfg = composed("+experiment=condition_budget", *WIDE_TINY, f"data.cache_dir={tmp_path}", "condition_budget.sets=[test,val]")
    sets = cb.budget_sets(cfg)
    splits = split_dataset(load_dataset(cfg.data), cfg.data.split)
    assert list(sets) == ["test", "val"]
    assert [t.positions.tobytes() for t in sets["test"]] == [t.positions.tobytes() for t in splits["test"]]
    assert {t.group for t in sets["test"]} == {2}  # data=tiny's test group
    with pytest.raises(PhaseRLError, match="data.source"):
        cb.check_budget_config(composed("+experiment=condition_budget", f"data.source={tmp_path}", "condition_budget.sets=[test]"))


@pytest.mark.slow
def test_the_stage_scores_both_sets_by_condition_with_two_checkpoints(tmp_path):
    other = tmp_path / "other.pt"
    other.write_bytes((cb.Path(cb.__file__).parent.parent / "checkpoints" / "estimator.pt").read_bytes())
    cfg = composed("+experiment=condition_budget", *WIDE_TINY, f"data.cache_dir={tmp_path / 'cache'}",
                   f"condition_budget.checkpoints=[shipped,{other}]")
    results = cb.evaluate_condition_budget(cfg, Run(dir=tmp_path))
    assert list(results["sets"]) == ["val", "ood"] and results["checkpoints"] == ["shipped", str(other)]
    for entry in results["sets"].values():
        first, protocol = entry["cells"][:2]
        assert (first["family"], first["n_trajectories"]) == ("all", entry["n_trajectories"])
        assert (protocol["family"], protocol["condition"], protocol["n_trajectories"]) == ("all", cb.PROTOCOL, entry["n_trajectories"])
        assert 0.0 < first["estimators"]["shipped"]["mean"] < np.pi
        for cell in entry["cells"]:  # the same weights: every paired difference is 0 (NaN: an empty cell)
            difference = cell["minus_shipped"][str(other)]["mean"]
            assert difference == 0.0 or (np.isnan(difference) and cell["n_trajectories"] == 0)
    families = {c["family"] for c in results["sets"]["ood"]["cells"]}
    assert "hesitations" in families and "stop" not in families
    conditions = {c["condition"] for c in results["sets"]["val"]["cells"]}
    assert {cb.STILL, cb.AFTER, "speed change", "diagonal"} <= conditions
    saved = json.loads((tmp_path / "results.json").read_text())["condition_budget"]
    assert saved == json.loads((tmp_path / "condition_budget.json").read_text())
    assert (tmp_path / "figures" / "condition_budget.png").is_file()
    assert "| stop | stopped: still samples |" in (tmp_path / "condition_budget.md").read_text()
    val = {c["condition"]: c["estimators"]["shipped"] for c in results["sets"]["val"]["cells"]}
    assert val[cb.PROTOCOL]["mean"] != val["all"]["mean"]  # the stops' samples count in the protocol's score
    ood = {c["condition"]: c["estimators"]["shipped"] for c in results["sets"]["ood"]["cells"]}
    assert ood[cb.PROTOCOL]["mean"] == pytest.approx(ood["all"]["mean"], abs=1e-9)  # no stops there


@pytest.mark.slow
@pytest.mark.parametrize("experiment", ["estimator_wide", "estimator_mixed"])
def test_a_wide_fine_tune_compares_with_the_shipped_one_on_tiny_settings(tmp_path, experiment):
    from phase_rl.train import run_stages

    mixed = () if experiment == "estimator_wide" else (  # its wide half tiny too, another seed
        "trainer.supervised.extra_data.wide.synthetic.groups=2", "trainer.supervised.extra_data.wide.synthetic.participants=2",
        "trainer.supervised.extra_data.wide.synthetic.trials=2", "trainer.supervised.extra_data.wide.synthetic.sinusoidal_groups=[]", "trainer.supervised.extra_data.wide.synthetic.duration_s=[15.0,20.0]",
        "trainer.supervised.extra_data.wide.split.train_groups=[1]", "trainer.supervised.extra_data.wide.split.test_groups=[2]")
    cfg = composed(f"+experiment={experiment}", *WIDE_TINY, *mixed, f"data.cache_dir={tmp_path / 'cache'}",
                   "trainer.supervised.epochs=1", "trainer.supervised.windows_per_epoch=256",
                   "trainer.supervised.sequence_length=30", "trainer.supervised.validation_windows=128",
                   "trainer.supervised.buffer_samples=[20,200]", "trainer.evaluation.buffer_samples=[200]",
                   "trainer.evaluation.baselines=[phase_portrait]", "progress=false")
    torch.set_num_threads(1)
    run = run_stages(cfg, tmp_path)
    budget = run.results["condition_budget"]
    assert budget["checkpoints"] == ["shipped", "trained"]
    assert budget["paths"]["trained"] == str(run.artifacts["estimator_checkpoint"])
    overall = budget["sets"]["val"]["cells"][0]
    assert np.isfinite(overall["minus_shipped"]["trained"]["mean"]) and overall["minus_shipped"]["trained"]["mean"] != 0.0
