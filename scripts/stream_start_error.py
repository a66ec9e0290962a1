"""How well an estimator does at the start of a stream, where every online user begins.

    python scripts/stream_start_error.py [--checkpoint P ...] [--samples 3 20 200] [--seconds 15] [--figure PNG]
        [--split val]

On the test set of the default synthetic dataset (groups 4-6, participants never seen; or
``--split val``, the held-out trials of the training participants) each
estimator runs from the start of each recording, calibrated on the first l samples, and is
scored against the offline labels (of the whole recording) over the first ``--seconds``:
mean circular error per second after the recording's start (from the first estimate at
l + w - 1 samples), over trajectories. A buffer that fits the axis with the other sign than
the labels' convention (a tie of two lab components) turns a whole trajectory by pi; those
trajectories (mean error above pi / 2) are counted and left out, as in the buffer sweep of
``estimator_eval``. ``--figure`` also draws the error over time (0.25 s bins), one panel per
l. ``docs/results.md`` §1 quotes its output.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch
from omegaconf import OmegaConf

from phase_rl.data.config import DataConfig
from phase_rl.data.dataset import load_dataset, split_dataset
from phase_rl.data.windows import LabelledBatch
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.step import estimate_offline
from phase_rl.signal.circular import circular_error

BINS_S = ((0, 1), (1, 2), (2, 3), (3, 5), (5, 10), (10, 15))
FIGURE_BIN_S = 0.25


def start_errors(estimator: TrainedEstimator, batch: LabelledBatch, samples: int,
                 seconds: float) -> tuple[list[float], int, torch.Tensor]:
    """Mean error in each of ``BINS_S`` (seconds after the recording's start), the number of
    trajectories left out as turned by pi, and the mean error of each ``FIGURE_BIN_S`` bin."""
    length = int(seconds * batch.rate)
    phases, _ = estimate_offline(estimator, batch.positions[:, :length], samples)
    error = circular_error(phases.double(), batch.labels[:, :length])
    scored = batch.observed[:, :length] & torch.isfinite(error)
    turned = error.nan_to_num(0.0).sum(1) / scored.sum(1).clamp(min=1) > math.pi / 2
    scored &= ~turned.unsqueeze(1)
    t = torch.arange(length) / batch.rate
    means = []
    for low, high in BINS_S:
        inside = scored & (t >= low) & (t < high)
        means.append(float(error[inside].mean()) if inside.any() else float("nan"))
    width = int(FIGURE_BIN_S * batch.rate)
    binned = torch.where(scored, error, 0.0)[:, : length // width * width].reshape(len(error), -1, width)
    counts = scored[:, : length // width * width].reshape(len(error), -1, width).sum((0, 2))
    curve = binned.sum((0, 2)) / counts.clamp(min=1)
    return means, int(turned.sum()), curve.masked_fill(counts == 0, float("nan"))


def plot_curves(curves: dict, samples: list[int], path: str) -> None:
    """Error over time after the start, one panel per buffer length, one line per checkpoint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(samples), figsize=(4 * len(samples), 3.2), sharey=True, squeeze=False)
    for ax, l in zip(axes[0], samples):
        for name, curve in curves[l].items():
            t = (torch.arange(len(curve)) + 0.5) * FIGURE_BIN_S
            ax.plot(t, curve, label=name)
        ax.set(title=f"buffer l = {l}", xlabel="time after the recording's start (s)", yscale="log")
    axes[0][0].set_ylabel("mean |error| (rad)")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="+", default=["shipped"], help="checkpoints ('shipped': the shipped one)")
    parser.add_argument("--samples", type=int, nargs="+", default=[3, 20, 200])
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--figure", help="also save the error over time here (PNG)")
    parser.add_argument("--split", default="test", choices=["val", "test"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    data = OmegaConf.structured(DataConfig)
    batch = LabelledBatch.from_trajectories(split_dataset(load_dataset(data), data.split)[args.split])
    bins = " | ".join(f"{low}-{high} s" for low, high in BINS_S)
    print(f"{args.split} set, {len(batch.names)} trajectories; error (rad) per span after the recording's start")
    print(f"| checkpoint | l | {bins} | turned by pi |")
    print("|" + " --- |" * (len(BINS_S) + 3))
    curves: dict = {samples: {} for samples in args.samples}
    for path in args.checkpoint:
        estimator = TrainedEstimator.load(None if path == "shipped" else path)
        name = "shipped" if path == "shipped" else Path(path).stem
        for samples in args.samples:
            means, turned, curves[samples][name] = start_errors(estimator, batch, samples, args.seconds)
            cells = " | ".join(f"{e:.3f}" for e in means)
            print(f"| {name} | {samples} | {cells} | {turned} |")
    if args.figure:
        plot_curves(curves, args.samples, args.figure)


if __name__ == "__main__":
    main()
