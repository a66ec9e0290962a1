"""Error of an estimator when the tempo of an ideal ellipse changes: how the loop's agent moves.

    python scripts/tempo_step_error.py [--checkpoint PATH] [--samples 200]

The ellipse of ``scripts/ellipse_error.py`` (0.1 mm noise), 30 s at 100 Hz, calibrated on the
first l samples, with its angular frequency

* constant at 4.3 rad/s (group 1's oscillators);
* stepping from 4.3 to 5.3 or to 3.3 rad/s at 10 s (the error before and in bins after);
* a random walk of steps of -0.5, 0 or +0.5 rad/s every 0.1 s within 3-6 rad/s (four seeds),
  as the DQN agent moves its own oscillator; scored from 5 s, with the error of the offline
  labels of the same motion (centre, PCA, Hilbert: what the estimator is trained to give)
  beside it.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from ellipse_error import RATE, ellipse_motion

from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.step import estimate_offline
from phase_rl.signal.circular import circular_error
from phase_rl.signal.labels import phase_labels

SAMPLES = 3000
STEP_AT = 1000
BINS_S = [(-1.5, 0.0), (0.0, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 4.0), (4.0, 7.0), (7.0, 15.0)]


def ellipse_error(estimator: TrainedEstimator, omega: torch.Tensor, samples: int, seed: int = 0):
    """Errors ``[F, T]`` of the estimate and of the offline labels of ellipses whose angular
    frequency is ``omega [F, T]`` (rad/s)."""
    positions, truth = ellipse_motion(torch.cumsum(omega / RATE, -1), seed)
    phases, _ = estimate_offline(estimator, positions, samples)
    return circular_error(phases.double(), truth), circular_error(phase_labels(positions, RATE), truth)


def random_walk(seeds: int, low: float = 3.0, high: float = 6.0, start: float = 4.3) -> torch.Tensor:
    """``[seeds, T]`` rad/s: a new frequency every 0.1 s, the last one -0.5, +0 or +0.5 rad/s."""
    rng = np.random.default_rng(0)
    omega = np.empty((seeds, SAMPLES))
    for row in omega:
        value = start
        for decision in range(SAMPLES // 10):
            value = float(np.clip(value + rng.choice([-0.5, 0.0, 0.5]), low, high))
            row[decision * 10 : (decision + 1) * 10] = value
    return torch.from_numpy(omega)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="estimator checkpoint (default: the shipped one)")
    parser.add_argument("--samples", type=int, default=200, help="calibration buffer length l")
    args = parser.parse_args()
    torch.set_num_threads(1)
    estimator = TrainedEstimator.load(args.checkpoint)
    omega = torch.full((3, SAMPLES), 4.3, dtype=torch.float64)
    omega[1, STEP_AT:], omega[2, STEP_AT:] = 5.3, 3.3
    error, _ = ellipse_error(estimator, omega, args.samples)
    bins = " | ".join(f"{a:+.1f} to {b:.1f} s" for a, b in BINS_S)
    print(f"| tempo (rad/s) | {bins} |")
    print("| --- |" + " --- |" * len(BINS_S))
    for row, name in enumerate(["4.3", "4.3 → 5.3 at 10 s", "4.3 → 3.3 at 10 s"]):
        values = [float(error[row, STEP_AT + int(a * RATE) : STEP_AT + int(b * RATE)].mean()) for a, b in BINS_S]
        print(f"| {name} | " + " | ".join(f"{v:.3f}" for v in values) + " |")
    walk, labels = ellipse_error(estimator, random_walk(4), args.samples)
    scored = slice(500, -int(RATE))  # (the labels' last second is at their Hilbert edge)
    print(f"random walk of ±0.5 rad/s steps every 0.1 s, 3-6 rad/s, from 5 s: {float(walk[:, scored].mean()):.4f} rad "
          f"(constant 4.3 rad/s: {float(error[0, scored].mean()):.4f}); its offline labels: {float(labels[:, scored].mean()):.4f}")


if __name__ == "__main__":
    main()
