"""Online evaluation of a phase estimator, as the paper does it (stage ``estimator_eval``).

For every validation and test trajectory the estimator runs sample by sample (it sees
only the past); its phase is compared with the offline PCA + Hilbert label; circular error
per sample -> mean per trajectory -> mean +- std per set. Every estimator, baseline and
buffer length is scored on the same samples (``EvaluationConfig.score_from_s`` to
``score_edge_s`` before the end, seen samples only).
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from omegaconf import DictConfig

from phase_rl.data.dataset import load_dataset, split_dataset
from phase_rl.data.windows import LabelledBatch
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.run import Run
from phase_rl.serving.step import calibrate, estimate_offline, stream_phases
from phase_rl.signal.baselines import estimate_baseline
from phase_rl.signal.circular import circular_error, orientation_free_error, set_summary

log = logging.getLogger("phase_rl")

PAPER = {"val": 0.078, "test": 0.158, "buffer_20": 0.178}
FIGURE_SECONDS = 10.0


def score(phases: torch.Tensor, batch: LabelledBatch, mask: torch.Tensor) -> tuple[dict, torch.Tensor, torch.Tensor]:
    """Summary (mean, std, n) over trajectories, the per-trajectory errors ``[N]`` (each in the
    orientation the estimator chose: :func:`orientation_free_error`) and where it is reversed ``[N]``."""
    per_trajectory, reversed_ = orientation_free_error(phases.double(), batch.labels, mask)
    return set_summary(per_trajectory), per_trajectory, reversed_


def checkpoint_to_evaluate(cfg: DictConfig, run: Run) -> str | None:
    """The configured checkpoint, else the one this run just trained, else None (shipped)."""
    return cfg.trainer.evaluation.checkpoint or run.artifacts.get("estimator_checkpoint")


def evaluate_estimator(cfg: DictConfig, run: Run) -> None:
    eval_cfg = cfg.trainer.evaluation
    path = checkpoint_to_evaluate(cfg, run)
    estimator = TrainedEstimator.load(path)
    splits = split_dataset(load_dataset(cfg.data), cfg.data.split)
    rate = estimator.rate
    results: dict = {"checkpoint": path or "shipped", "baselines": {}, "buffer_errors": {}, "sets": {}}
    batches = {}
    for name in ("val", "test"):
        if not splits[name]:
            continue
        batch = batches[name] = LabelledBatch.from_trajectories(splits[name])
        mask = batch.scoring_mask(eval_cfg.score_from_s, eval_cfg.score_edge_s)
        calibrated, frame = calibrate(batch.positions, None)  # shared by the LSTM and the baselines
        phases, _ = stream_phases(estimator, calibrated, frame)
        summary, _, _ = score(phases, batch, mask)
        results[f"{name}_error_mean"], results[f"{name}_error_std"] = summary["mean"], summary["std"]
        results["sets"][name] = {"lstm": summary, "n_trajectories": len(splits[name])}
        for baseline in eval_cfg.baselines:
            base_summary, _, _ = score(estimate_baseline(baseline, calibrated, rate), batch, mask)
            results["baselines"].setdefault(baseline, {})[name] = base_summary["mean"]
            results["sets"][name][baseline] = base_summary
        log.info("%s: LSTM %.4f +- %.4f rad over %d trajectories", name, summary["mean"], summary["std"], summary["n"])
        if name == "test":
            plot_estimate(batch, phases, calibrated, rate, run.path("figures", "phase_estimate.png"))

    sweep_set = "test" if "test" in batches else "val"
    batch = batches[sweep_set]
    mask = batch.scoring_mask(eval_cfg.score_from_s, eval_cfg.score_edge_s)
    for samples in eval_cfg.buffer_samples:
        phases, _ = estimate_offline(estimator, batch.positions, samples)
        # a buffer may fit the axis with the other sign than the labels' convention (a tie of two
        # lab components): scored in the orientation the estimator chose, and counted
        summary, _, reversed_axis = score(phases, batch, mask)
        calibrated, _ = calibrate(batch.positions, samples)
        portrait, _, _ = score(estimate_baseline("phase_portrait", calibrated, rate), batch, mask)
        results["buffer_errors"][str(samples)] = summary["mean"]
        results.setdefault("buffer_details", {})[str(samples)] = {
            "seconds": samples / rate, "lstm": summary, "phase_portrait": portrait,
            "reversed": int(reversed_axis.sum()),
        }
        log.info("buffer l=%d (%.2f s): LSTM %.4f (%d trajectories in the reversed orientation), phase portrait %.4f",
                 samples, samples / rate, summary["mean"], int(reversed_axis.sum()), portrait["mean"])
    results["buffer_set"] = sweep_set
    run.record(results)
    table = results_table(results)
    Path(run.path("results.md")).write_text(table)
    print(table)


def results_table(results: dict) -> str:
    """Markdown: our estimator and the baselines per set, the paper's numbers, the winner."""
    columns = ["set", "paper LSTM", "phase_rl LSTM", *results["baselines"], "best"]
    lines = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
    for name, entry in results["sets"].items():
        scores = {"lstm": entry["lstm"]["mean"], **{b: entry[b]["mean"] for b in results["baselines"]}}
        best = min(scores, key=scores.get)
        cells = [f"{entry['lstm']['mean']:.4f} ± {entry['lstm']['std']:.4f}"]
        cells += [f"{entry[b]['mean']:.4f} ± {entry[b]['std']:.4f}" for b in results["baselines"]]
        lines.append(f"| {name} | {PAPER[name]:.3f} | " + " | ".join(cells) + f" | {best} |")
    lines += ["", "| buffer l (samples) | seconds | phase_rl LSTM | trajectories in the reversed orientation | phase portrait |",
              "| --- | --- | --- | --- | --- |"]
    for samples, entry in results.get("buffer_details", {}).items():
        lines.append(
            f"| {samples} | {entry['seconds']:.2f} | {entry['lstm']['mean']:.4f} ± {entry['lstm']['std']:.4f} "
            f"| {entry['reversed']} | {entry['phase_portrait']['mean']:.4f} |"
        )
    return "\n".join(lines) + "\n"


def plot_estimate(batch: LabelledBatch, phases: torch.Tensor, calibrated: torch.Tensor, rate: float, path: Path) -> None:
    """The paper's figure: true vs estimated phase over 10 s, and the error below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start = int(5 * rate)
    window = slice(start, start + int(FIGURE_SECONDS * rate))
    t = torch.arange(batch.positions.shape[1])[window] / rate
    truth, estimate = batch.labels[0, window], phases[0, window].double()
    portrait = estimate_baseline("phase_portrait", calibrated[:1], rate)[0, window]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    top.plot(t, truth, "k", lw=2, label="offline PCA + Hilbert (truth)")
    top.plot(t, estimate, "C1", lw=1.2, label="LSTM, online")
    top.set(ylabel="phase (rad)", title=f"Online phase estimate — {batch.names[0]}")
    top.legend(loc="upper right", fontsize=8)
    bottom.plot(t, circular_error(estimate, truth), "C1", label="LSTM")
    bottom.plot(t, circular_error(portrait.double(), truth), "C0", alpha=0.6, label="phase portrait")
    bottom.set(xlabel="time (s)", ylabel="|error| (rad)")
    bottom.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
