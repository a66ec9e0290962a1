"""Estimators on the one real recording in reach: the Vicon Nexus sample (HAN1, HAN2).

    python scripts/real_sample.py [--checkpoint PATH ...] [--file CSV] [--buffers L ...] [--window START END]

The shipped LSTM (and each ``--checkpoint``) and the baselines, online, with a
whole-trajectory calibration and with a 2 s buffer (l = 200; ``--buffers``, 0 for the whole
trajectory, sets others), against the PCA + Hilbert
labels of the recording itself. Scored from 2.5 to 5.5 s of the 6 s recording: the labels'
edges and the buffer leave nothing else. Two markers over 3 s: a check against regressions.
``--window 0 2.5`` scores the stream's start instead, against labels less certain there.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from phase_rl.data.recordings import read_vicon_csv
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.step import calibrate, estimate_offline
from phase_rl.signal.baselines import estimate_baseline
from phase_rl.signal.circular import circular_error
from phase_rl.signal.labels import phase_labels

SAMPLE = Path(__file__).resolve().parents[1] / "tests" / "data" / "vicon_nexus_trajectories.csv"
MARKERS = ("HAN1", "HAN2")
BUFFERS = (0, 200)  # 0: calibrated on the whole trajectory
SCORED = (2.5, 5.5)  # seconds
BASELINES = ("phase_portrait", "echt", "afo")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="*", default=[], help="more estimator checkpoints")
    parser.add_argument("--file", type=Path, default=SAMPLE, help="a Vicon Nexus CSV with HAN1 and HAN2")
    parser.add_argument("--buffers", nargs="+", type=int, default=list(BUFFERS),
                        help="calibration buffers l in samples (0: the whole trajectory)")
    parser.add_argument("--window", nargs=2, type=float, default=list(SCORED), metavar=("START", "END"),
                        help="the seconds scored")
    args = parser.parse_args()
    buffers = [l or None for l in args.buffers]
    torch.set_num_threads(1)
    recordings = []
    for marker in MARKERS:
        trajectory = read_vicon_csv(args.file, marker)
        positions = torch.as_tensor(np.asarray(trajectory.positions), dtype=torch.float64)[None]
        recordings.append((positions, phase_labels(positions[0], trajectory.rate), trajectory.rate))

    def score(phases, labels) -> str:
        error = circular_error(torch.as_tensor(phases).double().reshape(-1), labels)
        start, end = (round(seconds * recordings[0][2]) for seconds in args.window)
        return f"{float(error[start:end].nanmean()):.3f}"

    rows = {}
    for path in [None, *args.checkpoint]:
        estimator = TrainedEstimator.load(path)
        rows[path or "phase_rl LSTM (shipped)"] = [
            score(estimate_offline(estimator, positions, l)[0], labels)
            for positions, labels, _ in recordings for l in buffers
        ]
    for name in BASELINES:
        cells = []
        for positions, labels, rate in recordings:
            for l in buffers:
                calibrated, _ = calibrate(positions, l)
                if l:
                    calibrated[:, : l - 1] = float("nan")  # nothing before the buffer is full
                cells.append(score(estimate_baseline(name, calibrated[0].numpy(), rate), labels))
        rows[name] = cells
    columns = [f"{m}, {'whole trajectory' if l is None else f'l = {l}'}" for m in MARKERS for l in buffers]
    print("| estimator | " + " | ".join(columns) + " |")
    print("| --- " * (len(columns) + 1) + "|")
    for name, cells in rows.items():
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
