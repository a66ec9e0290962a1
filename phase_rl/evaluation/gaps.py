"""Marker dropouts: the estimator's error around planted gaps of increasing length (stage ``gap_eval``).

Motion capture loses markers to occlusion. Into every test trajectory that has no gap of
its own, one gap of ``L`` seconds (NaN samples) is planted at a seeded random time after
the warm-up; the estimator runs online with a calibration buffer, as ``estimate`` does,
and is scored against the labels of the intact trajectory over three spans: the cycle
before the gap, the gap itself (extrapolated at the recent frequency) and the cycle after
it (one cycle = the trajectory's mean period). Also counted: NaN outputs after warm-up,
which must never happen.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from phase_rl.data.dataset import load_dataset, split_dataset
from phase_rl.data.windows import LabelledBatch
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.run import Run
from phase_rl.serving.step import estimate_offline
from phase_rl.signal.circular import circular_error
from phase_rl.evaluation.estimator_eval import checkpoint_to_evaluate

log = logging.getLogger("phase_rl")

MARGIN_S = 5.0  # the gap starts this long after the warm-up and ends this long before the end


def mean_periods(batch: LabelledBatch) -> torch.Tensor:
    """Mean period ``[N]`` in samples of each trajectory, from its unwrapped labels."""
    periods = []
    for labels, length in zip(batch.labels, batch.lengths.tolist()):
        unwrapped = np.unwrap(labels[:length].numpy())
        periods.append(2 * math.pi * (length - 1) / abs(unwrapped[-1] - unwrapped[0]))
    return torch.tensor(periods)


def plant_gaps(batch: LabelledBatch, gap: int, earliest: int, seed: int) -> torch.Tensor:
    """Start sample ``[N]`` of one gap of ``gap`` samples per trajectory, seeded, in ``[earliest, end - margin]``."""
    rng = np.random.default_rng(seed)
    margin = int(MARGIN_S * batch.rate)
    latest = batch.lengths - gap - margin
    return torch.tensor([int(rng.integers(earliest, max(earliest, int(last)) + 1)) for last in latest])


def span_error(error: torch.Tensor, start: torch.Tensor, stop: torch.Tensor) -> torch.Tensor:
    """Mean of ``error [N, T]`` over ``[start, stop)`` of each row (NaN-free spans)."""
    t = torch.arange(error.shape[1])
    inside = (t >= start[:, None]) & (t < stop[:, None])
    return torch.where(inside, error, 0.0).sum(1) / inside.sum(1).clamp(min=1)


def evaluate_gaps(cfg: DictConfig, run: Run) -> None:
    gap_cfg = cfg.trainer.gaps
    estimator = TrainedEstimator.load(checkpoint_to_evaluate(cfg, run))
    test = [t for t in split_dataset(load_dataset(cfg.data), cfg.data.split)["test"] if np.isfinite(t.positions).all()]
    batch = LabelledBatch.from_trajectories(test)
    rate, samples = batch.rate, gap_cfg.calibration_samples
    warmup = samples + estimator.config.window
    period = mean_periods(batch).round().long()
    results: dict = {"calibration_samples": samples, "trajectories": len(test), "gaps": {}}
    examples = {}
    for seconds in gap_cfg.gap_s:
        gap = max(1, round(seconds * rate))
        start = plant_gaps(batch, gap, warmup + int(MARGIN_S * rate), gap_cfg.seed)
        stop = start + gap
        positions = batch.positions.clone()
        t = torch.arange(positions.shape[1])
        positions[(t >= start[:, None]) & (t < stop[:, None])] = float("nan")
        phases, measured = estimate_offline(estimator, positions, samples)
        error = circular_error(phases.double(), batch.labels)
        real = t[None, :] < batch.lengths[:, None]
        nan_after_warmup = int((torch.isnan(phases) & real & (t[None, :] >= warmup - 1)).sum())
        before = span_error(error, start - period, start)
        during = span_error(error, start, stop)
        after = span_error(error, stop, stop + period)
        extrapolated = (~measured & real & (t[None, :] >= warmup)).sum(1).double()
        ratio = after / before
        entry = {
            "samples": gap,
            "before_mean": before.mean().item(),
            "during_mean": during.mean().item(),
            "after_mean": after.mean().item(),
            "after_over_before_median": ratio.median().item(),
            "within_2x_fraction": (ratio <= 2.0).double().mean().item(),
            "extrapolated_samples_mean": extrapolated.mean().item(),
            "nan_after_warmup": nan_after_warmup,
        }
        results["gaps"][f"{seconds:g}"] = entry
        examples[seconds] = (phases[0], error[0], int(start[0]), int(stop[0]))
        log.info(
            "gap %.2f s: error before %.4f, during %.4f, after %.4f rad (after <= 2x before in %.0f %%), %d NaN",
            seconds, entry["before_mean"], entry["during_mean"], entry["after_mean"],
            100 * entry["within_2x_fraction"], nan_after_warmup,
        )
    run.record({"gap_eval": results})
    table = gap_table(results)
    Path(run.path("gap_eval.md")).write_text(table)
    print(table)
    plot_gaps(results, examples, batch, rate, run.path("figures", "gap_eval.png"))


def gap_table(results: dict) -> str:
    lines = [
        f"calibration buffer l = {results['calibration_samples']}, {results['trajectories']} test trajectories",
        "",
        "| gap (s) | error, cycle before | error during the gap | error, cycle after | after ≤ 2× before | NaN after warm-up |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for seconds, e in results["gaps"].items():
        lines.append(
            f"| {seconds} | {e['before_mean']:.4f} | {e['during_mean']:.4f} | {e['after_mean']:.4f} "
            f"| {100 * e['within_2x_fraction']:.0f} % | {e['nan_after_warmup']} |"
        )
    return "\n".join(lines) + "\n"


def plot_gaps(results: dict, examples: dict, batch: LabelledBatch, rate: float, path: Path) -> None:
    """Error vs gap length (before / during / after), and one trajectory around its longest gap."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lengths = [float(s) for s in results["gaps"]]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.6))
    for key, label, style in (("before_mean", "cycle before", "o-"), ("during_mean", "during the gap", "s-"),
                              ("after_mean", "cycle after", "^-")):
        left.plot(lengths, [e[key] for e in results["gaps"].values()], style, label=label)
    left.set(xscale="log", xlabel="gap length (s)", ylabel="mean |error| (rad)", title="Error around a marker gap")
    left.legend(fontsize=8)
    seconds = max(examples)
    phases, error, start, stop = examples[seconds]
    window = slice(max(0, start - int(3 * rate)), stop + int(3 * rate))
    t = torch.arange(len(phases))[window] / rate
    right.plot(t, batch.labels[0, window], "k", lw=2, label="truth (intact trajectory)")
    right.plot(t, phases[window], "C1", lw=1.2, label="LSTM, online")
    right.axvspan(start / rate, stop / rate, color="0.85", label=f"gap of {seconds:g} s")
    right.set(xlabel="time (s)", ylabel="phase (rad)", title=batch.names[0])
    right.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
