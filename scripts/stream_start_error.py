"""How well an estimator does at the start of a stream, where every online user begins.

    python scripts/stream_start_error.py [--checkpoint P ...] [--samples 3 20 200] [--seconds 15]

On the test set of the default synthetic dataset (groups 4-6, participants never seen) each
estimator runs from the start of each recording, calibrated on the first l samples, and is
scored against the offline labels (of the whole recording) over the first ``--seconds``:
mean circular error per second after the recording's start (from the first estimate at
l + w - 1 samples), over trajectories. ``docs/results.md`` §1 quotes its output.
"""

from __future__ import annotations

import argparse

import torch
from omegaconf import OmegaConf

from phase_rl.data.config import DataConfig
from phase_rl.data.dataset import load_dataset, split_dataset
from phase_rl.data.windows import LabelledBatch
from phase_rl.estimator import estimate_offline
from phase_rl.modules.estimator import TrainedEstimator
from phase_rl.signal.circular import circular_error

BINS_S = ((0, 1), (1, 2), (2, 3), (3, 5), (5, 10), (10, 15))


def start_errors(estimator: TrainedEstimator, batch: LabelledBatch, samples: int, seconds: float) -> list[float]:
    """Mean error in each of ``BINS_S`` (seconds after the recording's start)."""
    length = int(seconds * batch.rate)
    phases, _ = estimate_offline(estimator, batch.positions[:, :length], samples)
    error = circular_error(phases.double(), batch.labels[:, :length])
    scored = batch.observed[:, :length] & torch.isfinite(error)
    t = torch.arange(length) / batch.rate
    means = []
    for low, high in BINS_S:
        inside = scored & (t >= low) & (t < high)
        means.append(float(error[inside].mean()) if inside.any() else float("nan"))
    return means


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="+", default=[None], help="checkpoints (default: the shipped one)")
    parser.add_argument("--samples", type=int, nargs="+", default=[3, 20, 200])
    parser.add_argument("--seconds", type=float, default=15.0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    data = OmegaConf.structured(DataConfig)
    batch = LabelledBatch.from_trajectories(split_dataset(load_dataset(data), data.split)["test"])
    bins = " | ".join(f"{low}-{high} s" for low, high in BINS_S)
    print(f"test set, {len(batch.names)} trajectories; error (rad) per span after the recording's start")
    print(f"| checkpoint | l | {bins} |")
    print("|" + " --- |" * (len(BINS_S) + 2))
    for path in args.checkpoint:
        estimator = TrainedEstimator.load(path)
        for samples in args.samples:
            cells = " | ".join(f"{e:.3f}" for e in start_errors(estimator, batch, samples, args.seconds))
            print(f"| {path or 'shipped'} | {samples} | {cells} |")


if __name__ == "__main__":
    main()
