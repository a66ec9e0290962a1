"""The ``error_budget`` stage: where the estimator's error comes from, one nuisance removed at a time.

The run's synthetic dataset (``data``) is generated again with one of its nuisances set to
zero: measurement noise, the drift of the movement's centre, period jitter, tempo drift,
marker gaps. Each trajectory's other draws stay the same (each trait has its own random
draws, ``phase_rl/data/synthetic.py``), so the twin differs from the original by that nuisance
alone. The estimator (``trainer.evaluation.checkpoint``, else this run's, else the shipped one)
is scored online as ``estimator_eval`` scores it (whole-trajectory calibration, from
``score_from_s`` to ``score_edge_s`` before the end) on the validation and test sets.

The centre drift acts twice: on what the estimator sees, and on the offline labels (the
Hilbert transform of a drifting projection is not the phase of the stroke). Two more rows
separate the two: the estimator on the drifting recording scored against the labels of the
drift-free twin, and the labels of the two against each other.
"""

from __future__ import annotations

import logging

import torch
from omegaconf import DictConfig, OmegaConf

from phase_rl.data.dataset import load_dataset, split_dataset
from phase_rl.data.windows import LabelledBatch
from phase_rl.errors import PhaseRLError
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.run import Run
from phase_rl.serving.step import calibrate, stream_phases
from phase_rl.signal.circular import circular_error
from phase_rl.evaluation.estimator_eval import checkpoint_to_evaluate, score

log = logging.getLogger("phase_rl")

#: each nuisance and the ``data.synthetic`` values that remove it
NUISANCES = {
    "none removed": {},
    "measurement noise": {"noise_m": [0.0, 0.0]},
    "centre drift": {"centre_drift_m": [0.0, 0.0]},
    "period jitter": {"period_jitter": [0.0, 0.0]},
    "tempo drift": {"frequency_drift": 0.0},
    "marker gaps": {"gap_trial_fraction": 0.0},
}
SETS = ("val", "test")


def scored_sets(cfg: DictConfig, estimator: TrainedEstimator, changes: dict) -> dict:
    """Per set: the batch of the dataset with ``changes``, the estimator's phases and the scoring mask."""
    data = OmegaConf.merge(cfg.data, {"synthetic": changes})
    splits = split_dataset(load_dataset(data), data.split)
    evaluation = cfg.trainer.evaluation
    out = {}
    for name in SETS:
        batch = LabelledBatch.from_trajectories(splits[name])
        calibrated, frame = calibrate(batch.positions, None)
        phases, _ = stream_phases(estimator, calibrated, frame)
        out[name] = (batch, phases, batch.scoring_mask(evaluation.score_from_s, evaluation.score_edge_s))
    return out


def evaluate_error_budget(cfg: DictConfig, run: Run) -> dict:
    """The ``error_budget`` stage: results.json ``error_budget``, ``error_budget.md`` and a figure."""
    if cfg.data.source != "synthetic":
        raise PhaseRLError(f"data.source: the error budget regenerates the synthetic dataset, got {cfg.data.source!r}")
    estimator = TrainedEstimator.load(checkpoint_to_evaluate(cfg, run))
    rows, sets = {}, {}
    for nuisance, changes in NUISANCES.items():
        sets[nuisance] = scored_sets(cfg, estimator, changes)
        rows[nuisance] = {name: score(phases, batch, mask)[0]["mean"]
                          for name, (batch, phases, mask) in sets[nuisance].items()}
        log.info("error budget, %s: val %.4f, test %.4f rad", nuisance, rows[nuisance]["val"], rows[nuisance]["test"])
    original, drift_free = sets["none removed"], sets["centre drift"]
    rows["drifting input, drift-free labels"] = {
        name: score(original[name][1], drift_free[name][0], original[name][2])[0]["mean"] for name in SETS}
    rows["labels: drifting vs drift-free twin"] = {
        name: float(circular_error(original[name][0].labels, drift_free[name][0].labels)[original[name][2]].mean())
        for name in SETS}
    run.record({"error_budget": {"checkpoint": checkpoint_to_evaluate(cfg, run) or "shipped", "rows": rows}})
    table = "| nuisance removed | validation (rad) | test (rad) |\n| --- | --- | --- |\n" + "".join(
        f"| {name} | {row['val']:.4f} | {row['test']:.4f} |\n" for name, row in rows.items())
    run.path("error_budget.md").write_text(table)
    print(table)
    plot_error_budget(rows, run.path("figures", "error_budget.png"))
    return rows


def plot_error_budget(rows: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [name for name in rows if name in NUISANCES]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for offset, (split, label) in enumerate((("val", "validation"), ("test", "test"))):
        ax.barh([i + 0.4 * offset for i in range(len(names))], [rows[n][split] for n in names], height=0.4, label=label)
    ax.set_yticks([i + 0.2 for i in range(len(names))], names)
    ax.set_xlabel("mean circular error (rad)")
    ax.set_title("estimator error with one nuisance removed")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
