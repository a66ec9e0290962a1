"""Error of an estimator on ideal ellipses: the motion the closed loop's synthesis draws.

    python scripts/ellipse_error.py [--checkpoint PATH] [--samples 3 200] [--hz 0.5 0.7 0.9]

x = (b_x cos θ, b_y sin θ, 0) + N(0, 0.1 mm) with θ = 2π f t, for 45 s at 100 Hz, calibrated on a
buffer of the first l samples, estimated online by the LSTM and by the phase-portrait
baseline. The error against θ itself (here the offline label is θ) is averaged from 3 s to
1 s before the end, as in the estimator's evaluation, and from the first estimate on
(``from start``: what a 30 s closed-loop trial also counts).
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch

from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.step import calibrate, estimate_offline
from phase_rl.signal.baselines import estimate_baseline
from phase_rl.signal.circular import circular_error

RATE = 100.0
SECONDS = 45.0
AXES_M = (0.15, 0.03)  # half-ranges of x and y: the motion synthesis of the first test trajectory is close
NOISE_M = 1e-4


def ellipse_motion(theta: torch.Tensor, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions ``[..., T, 3]`` of the ideal ellipse at phases ``theta [..., T]`` (float64,
    unwrapped), with NOISE_M of noise, and those phases wrapped."""
    generator = torch.Generator().manual_seed(seed)
    clean = torch.stack([AXES_M[0] * torch.cos(theta), AXES_M[1] * torch.sin(theta), torch.zeros_like(theta)], -1)
    noise = NOISE_M * torch.randn(clean.shape, generator=generator, dtype=torch.float64)
    return clean + noise, torch.atan2(torch.sin(theta), torch.cos(theta))


def ellipses(frequencies: list[float], seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Positions ``[F, T, 3]`` and phases ``[F, T]``, one ellipse per frequency."""
    t = torch.arange(int(SECONDS * RATE), dtype=torch.float64) / RATE
    return ellipse_motion(2 * math.pi * torch.tensor(frequencies, dtype=torch.float64)[:, None] * t, seed)


def mean_error(phases: torch.Tensor, truth: torch.Tensor, start: int) -> float:
    error = circular_error(phases[:, start : -int(RATE)].double(), truth[:, start : -int(RATE)])
    return float(error.nanmean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="estimator checkpoint (default: the shipped one)")
    parser.add_argument("--samples", type=int, nargs="+", default=[3, 200], help="calibration buffer lengths l")
    parser.add_argument("--hz", type=float, nargs="+", default=[0.5, 0.7, 0.9], help="frequencies")
    args = parser.parse_args()
    torch.set_num_threads(1)
    estimator = TrainedEstimator.load(args.checkpoint)
    positions, truth = ellipses(args.hz)
    print("| l | f (Hz) | LSTM, from 3 s | LSTM, from start | phase portrait, from 3 s |")
    print("| --- | --- | --- | --- | --- |")
    for samples in args.samples:
        lstm, _ = estimate_offline(estimator, positions, samples)
        calibrated, _ = calibrate(positions, samples)
        calibrated[:, : samples - 1] = float("nan")
        portrait = torch.from_numpy(np.stack([estimate_baseline("phase_portrait", c.numpy(), RATE) for c in calibrated]))
        first = samples + estimator.config.window
        for i, hz in enumerate(args.hz):
            row = slice(i, i + 1)
            print(f"| {samples} | {hz} | {mean_error(lstm[row], truth[row], int(3 * RATE)):.4f} "
                  f"| {mean_error(lstm[row], truth[row], first):.4f} "
                  f"| {mean_error(portrait[row], truth[row], int(3 * RATE)):.4f} |")


if __name__ == "__main__":
    main()
