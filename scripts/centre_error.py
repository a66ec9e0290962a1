"""How fast the adaptive features' centre converges after a short calibration buffer.

    python scripts/centre_error.py [--samples 3] [--handover none 6 20 30]

Pure sinusoids (0.1 m, 2 mm noise) at 0.3 / 0.5 / 0.8 Hz from 12 start phases; the centre
(:func:`phase_rl.signal.features.running_centre`) after a buffer of ``--samples``, for each
hand-over time (none: the running mean alone). Prints its error in amplitudes, averaged
over the start phases: over the first 5 s, over 5-25 s, and at 1, 2, 3, 5 and 10 s.
"""

from __future__ import annotations

import argparse
import math

import torch

from phase_rl.signal.features import (
    FeatureConfig,
    FeatureState,
    feature_step,
    running_centre,
)

RATE = 100.0
AMPLITUDE = 0.1


def centre_errors(hz: float, samples: int, handover_s: float | None, seconds: float = 25.0) -> torch.Tensor:
    """Centre error ``[T]`` in amplitudes, mean over 12 start phases (one batch)."""
    config = FeatureConfig(handover_s=handover_s)
    generator = torch.Generator().manual_seed(0)
    t = torch.arange(int(seconds * RATE) + samples, dtype=torch.float64) / RATE
    start = torch.arange(12, dtype=torch.float64).unsqueeze(-1) * (2 * math.pi / 12)
    theta = 2 * math.pi * hz * t + start  # [12, T]
    clean = AMPLITUDE * torch.stack([torch.cos(theta), 0.2 * torch.sin(theta), torch.zeros_like(theta)], -1)
    positions = clean + 0.002 * torch.randn(clean.shape, generator=generator, dtype=torch.float64)
    buffer_centre = positions[:, :samples].mean(1, keepdim=True)
    offset = positions - buffer_centre  # calibrated by the buffer's centre (axis already on +x)
    true_centre = -buffer_centre[:, 0]
    state = FeatureState.initial((12,), config, torch.float64, calibration_samples=samples)
    errors = []
    for k in range(samples, offset.shape[1]):
        _, _, state = feature_step(state, offset[:, k], RATE, config)
        errors.append((running_centre(state, RATE, config) - true_centre).norm(dim=-1).mean() / AMPLITUDE)
    return torch.stack(errors)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=3)
    parser.add_argument("--handover", type=lambda v: None if v == "none" else float(v), nargs="+",
                        default=[None, 6.0, 20.0, 30.0])
    args = parser.parse_args()
    at = (1, 2, 3, 5, 10)
    print(f"buffer of {args.samples} samples; centre error in amplitudes (first 5 s, 5-25 s, at {at} s)")
    for hz in (0.3, 0.5, 0.8):
        for handover_s in args.handover:
            e = centre_errors(hz, args.samples, handover_s)
            points = " ".join(f"{float(e[int(s * RATE) - 1]):.3f}" for s in at)
            label = "none" if handover_s is None else f"{handover_s:g} s"
            print(f"{hz} Hz, hand-over {label}: {float(e[:500].mean()):.3f}, {float(e[500:].mean()):.3f}; {points}")


if __name__ == "__main__":
    main()
