"""Where the estimator's validation and test error comes from: one nuisance removed at a time.

    python scripts/error_budget.py [--checkpoint PATH]

The synthetic protocol dataset (``data=synthetic``) is generated again with one of its
nuisances set to zero: measurement noise, the drift of the movement's centre, period jitter,
tempo drift, marker gaps. Each trajectory's other draws stay the same (each trait has its own
random draws, ``phase_rl/data/synthetic.py``), so the twin differs from the original by that
nuisance alone. The estimator (the shipped one, or ``--checkpoint``) is scored online, as
``+experiment=estimator_eval`` scores it (whole-trajectory calibration, scored from 3 s to 1 s
before the end), against the labels of the twin itself.

The centre drift acts twice: on what the estimator sees, and on the offline labels (the
Hilbert transform of a drifting projection is not the phase of the stroke). The last rows
separate the two: the estimator on the drifting recording, scored against the labels of the
drift-free twin, and the labels of the two against each other.
"""

from __future__ import annotations

import argparse

import torch
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

import phase_rl.config  # noqa: F401 (registers the config schema)
from phase_rl.data.dataset import load_dataset, split_dataset
from phase_rl.data.windows import LabelledBatch
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.step import calibrate, stream_phases
from phase_rl.signal.circular import circular_error
from phase_rl.train import CONF_DIR
from phase_rl.trainers.evaluation import score

NUISANCES = {
    "none removed": [],
    "measurement noise": ["data.synthetic.noise_m=[0.0,0.0]"],
    "centre drift": ["data.synthetic.centre_drift_m=[0.0,0.0]"],
    "period jitter": ["data.synthetic.period_jitter=[0.0,0.0]"],
    "tempo drift": ["data.synthetic.frequency_drift=0.0"],
    "marker gaps": ["data.synthetic.gap_trial_fraction=0.0"],
}
SETS = ("val", "test")


def batches(overrides: list[str]) -> tuple[dict[str, LabelledBatch], DictConfig]:
    """The validation and test sets of ``data=synthetic`` with ``overrides``, and how they are scored."""
    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=estimator_eval", "data=synthetic", *overrides])
    splits = split_dataset(load_dataset(cfg.data), cfg.data.split)
    return {name: LabelledBatch.from_trajectories(splits[name]) for name in SETS}, cfg.trainer.evaluation


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="estimator checkpoint (default: the shipped one)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    estimator = TrainedEstimator.load(args.checkpoint)
    print("| nuisance removed | validation | test |\n| --- | --- | --- |")
    original, drift_free = {}, {}  # per set: (batch, phases, mask) of the original; the drift-free batch
    for nuisance, overrides in NUISANCES.items():
        sets, evaluation = batches(overrides)
        errors = []
        for name, batch in sets.items():
            calibrated, frame = calibrate(batch.positions, None)
            phases, _ = stream_phases(estimator, calibrated, frame)
            mask = batch.scoring_mask(evaluation.score_from_s, evaluation.score_edge_s)
            errors.append(score(phases, batch, mask)[0]["mean"])
            if not overrides:
                original[name] = batch, phases, mask
        if nuisance == "centre drift":
            drift_free = sets
        print(f"| {nuisance} | {errors[0]:.4f} | {errors[1]:.4f} |", flush=True)
    seen, labels = [], []
    for name in SETS:
        batch, phases, mask = original[name]
        seen.append(score(phases, drift_free[name], mask)[0]["mean"])
        labels.append(float(circular_error(batch.labels, drift_free[name].labels)[mask].mean()))
    print(f"| drifting input, drift-free labels | {seen[0]:.4f} | {seen[1]:.4f} |")
    print(f"| labels of the drifting vs the drift-free twin (per sample) | {labels[0]:.4f} | {labels[1]:.4f} |")

if __name__ == "__main__":
    main()
