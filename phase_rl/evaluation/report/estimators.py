"""Report part ``estimators``: the sets, the baselines tuned on ``val``, the errors with intervals
clustered by participant, and the buffer table (docs/protocol.md, sections 2-4)."""

from __future__ import annotations

import itertools
import logging

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from phase_rl.data.dataset import load_dataset, load_synthetic, split_dataset
from phase_rl.data.out_of_family import generate_out_of_family
from phase_rl.data.trajectory import Trajectory
from phase_rl.data.windows import LabelledBatch
from phase_rl.evaluation.statistics import cluster_bootstrap
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.step import calibrate, estimate_offline, stream_phases
from phase_rl.signal.baselines import estimate_baseline
from phase_rl.signal.circular import excess_jumps, orientation_free_error, set_summary

log = logging.getLogger("phase_rl")

PAPER = {"val": 0.078, "test": 0.158}
PAPER_BUFFER = {10: 0.267, 20: 0.178}  # the paper's "l = 10" and "l = 20"
SET_ROLES = {"val": "validation (tuning)", "dev": "development (chose what shipped)", "test": "test (fresh)",
             "ood": "out-of-family test"}


def validation_set(cfg: DictConfig) -> list[Trajectory]:
    """``val``: the validation split of the run's data."""
    members = split_dataset(load_dataset(cfg.data), cfg.data.split)["val"]
    limit = cfg.trainer.report.estimators.max_trajectories
    return members[:limit] if limit else members


def report_sets(cfg: DictConfig) -> dict[str, list[Trajectory]]:
    """``val`` and ``dev`` (the run's data split), the fresh ``test`` and the ``ood`` sets."""
    ecfg = cfg.trainer.report.estimators
    splits = split_dataset(load_dataset(cfg.data), cfg.data.split)
    test = load_synthetic(OmegaConf.to_object(ecfg.test_data), cfg.data.cache_dir)
    sets = {"val": splits["val"], "dev": splits["test"], "test": test, "ood": generate_out_of_family(OmegaConf.to_object(ecfg.ood))}
    if ecfg.max_trajectories:
        sets = {name: members[: ecfg.max_trajectories] for name, members in sets.items()}
    return sets


def participants(trajectories: list[Trajectory]) -> list[str]:
    """The cluster of each trajectory: its set's participant."""
    return [f"{t.source}:g{t.group}:p{t.participant}" for t in trajectories]


class ScoredSet:
    """A set's labelled batch, calibrated positions and scoring mask: every method is scored on it alike."""

    def __init__(self, trajectories: list[Trajectory], score_from_s: float, edge_s: float):
        self.trajectories = trajectories
        self.batch = LabelledBatch.from_trajectories(trajectories)
        self.rate = float(trajectories[0].rate)
        self.mask = self.batch.scoring_mask(score_from_s, edge_s)
        self.calibrated, self.frame = calibrate(self.batch.positions, None)
        self.clusters = participants(trajectories)

    def errors(self, phases: torch.Tensor) -> np.ndarray:
        """Mean circular error per trajectory ``[N]``, in the orientation the method chose
        (docs/protocol.md, section 3); ``self.reversed`` says where that is the reversed one."""
        errors, self.reversed = orientation_free_error(phases.double(), self.batch.labels, self.mask)
        return errors.numpy()

    def baseline_errors(self, name: str, parameters: dict) -> np.ndarray:
        return self.errors(estimate_baseline(name, self.calibrated, self.rate, **parameters))


def grid_points(grid: dict) -> list[dict]:
    keys = list(grid)
    return [dict(zip(keys, values)) for values in itertools.product(*(grid[k] for k in keys))]


def tune_baseline(name: str, grid: dict, val: ScoredSet) -> dict:
    """Every grid point's mean ``val`` error and the lowest one's parameters (docs/protocol.md, section 4)."""
    points = []
    for parameters in grid_points(grid):
        error = float(np.nanmean(val.baseline_errors(name, parameters)))
        points.append({"parameters": parameters, "val_error": error})
        log.info("tune %s %s: val %.4f", name, parameters, error)
    best = min(points, key=lambda p: p["val_error"])
    default = float(np.nanmean(val.baseline_errors(name, {})))
    return {"grid": grid, "points": points, "chosen": best["parameters"], "val_error": best["val_error"],
            "default_val_error": default}


def score_set(scored: ScoredSet, estimator: TrainedEstimator, tuned: dict, resamples: int) -> dict:
    """The LSTM's and each tuned baseline's error (trajectory mean ± std; participant mean with
    its clustered interval) and the paired LSTM − baseline differences."""
    errors = {"lstm": scored.errors(stream_phases(estimator, scored.calibrated, scored.frame)[0])}
    for name, entry in tuned.items():
        errors[name] = scored.baseline_errors(name, entry["chosen"])
    methods = {name: {"trajectories": set_summary(torch.from_numpy(e)),
                      "participants": cluster_bootstrap(e, scored.clusters, resamples)} for name, e in errors.items()}
    differences = {name: cluster_bootstrap(errors["lstm"] - errors[name], scored.clusters, resamples)
                   for name in tuned}
    return {"methods": methods, "lstm_minus": differences, "n_trajectories": len(scored.trajectories),
            "n_participants": len(set(scored.clusters))}


def buffer_rows(trajectories: list[Trajectory], estimator: TrainedEstimator, portrait: dict, ecfg: DictConfig,
                edge_s: float) -> dict:
    """The LSTM and the tuned phase portrait calibrated on the first l samples, every l scored on
    the same samples; trajectories scored in the reversed orientation counted."""
    scored = ScoredSet(trajectories, float(ecfg.buffer_score_from_s), edge_s)
    rows = {}
    for samples in ecfg.buffer_samples:
        phases, measured = estimate_offline(estimator, scored.batch.positions, int(samples))
        lstm = scored.errors(phases)
        reversed_axis = scored.reversed.numpy()
        jumps = excess_jumps(phases.double(), scored.batch.labels, measured)  # over the whole output, start included
        calibrated, _ = calibrate(scored.batch.positions, int(samples))
        calibrated[:, : int(samples) - 1] = float("nan")  # the buffer's samples, withheld as from the LSTM
        phase_portrait = scored.errors(estimate_baseline("phase_portrait", calibrated, scored.rate, **portrait))
        rows[str(samples)] = {
            "seconds": int(samples) / scored.rate, "lstm": float(np.nanmean(lstm)),
            "lstm_participants": cluster_bootstrap(lstm, scored.clusters, int(ecfg.resamples)),
            "reversed": int(reversed_axis.sum()),
            "jumps": int(jumps.sum()), "jump_trajectories": int((jumps > 0).sum()),
            "phase_portrait": float(np.nanmean(phase_portrait)),
        }
        log.info("buffer l=%d: LSTM %.4f (%d reversed), phase portrait %.4f", samples, rows[str(samples)]["lstm"],
                 rows[str(samples)]["reversed"], rows[str(samples)]["phase_portrait"])
    return rows


def run_tuning(cfg: DictConfig) -> dict:
    """Every baseline's grid search on ``val`` (docs/protocol.md, section 4)."""
    ecfg, eval_cfg = cfg.trainer.report.estimators, cfg.trainer.evaluation
    val = ScoredSet(validation_set(cfg), float(eval_cfg.score_from_s), float(eval_cfg.score_edge_s))
    return {name: tune_baseline(name, OmegaConf.to_container(grid), val) for name, grid in ecfg.grids.items()}


def run_estimators(cfg: DictConfig, tuned: dict) -> dict:
    """The part's results: every set scored with the tuned baselines, the buffer table on ``test``."""
    ecfg, eval_cfg = cfg.trainer.report.estimators, cfg.trainer.evaluation
    estimator = TrainedEstimator.load(cfg.trainer.evaluation.checkpoint)
    score_from, edge = float(eval_cfg.score_from_s), float(eval_cfg.score_edge_s)
    results = {"sets": {}, "score_from_s": score_from, "score_edge_s": edge,
               "baseline_parameters": {name: entry["chosen"] for name, entry in tuned.items()}}
    for name, members in report_sets(cfg).items():
        results["sets"][name] = score_set(ScoredSet(members, score_from, edge), estimator, tuned, int(ecfg.resamples))
        log.info("%s: LSTM %.4f rad over %d participants", name,
                 results["sets"][name]["methods"]["lstm"]["participants"]["mean"], results["sets"][name]["n_participants"])
        if name == "test":
            portrait = tuned["phase_portrait"]["chosen"] if "phase_portrait" in tuned else {}
            results["buffers"] = buffer_rows(members, estimator, portrait, ecfg, edge)
    return results


def _interval(entry: dict) -> str:
    return f"{entry['mean']:.4f} ({entry['low']:.4f} to {entry['high']:.4f})"


def estimator_tables(results: dict) -> str:
    """Markdown: errors per set and method, the paired differences, the tuning, the buffer table."""
    sets = results["sets"]
    methods = list(next(iter(sets.values()))["methods"])
    lines = ["| set | role | participants / trajectories | paper LSTM | " + " | ".join(methods) + " |",
             "|" + " --- |" * (4 + len(methods))]
    for name, entry in sets.items():
        cells = [_interval(entry["methods"][m]["participants"]) for m in methods]
        paper = f"{PAPER[name]:.3f}" if name in PAPER else "—"
        lines.append(f"| {name} | {SET_ROLES.get(name, name)} | {entry['n_participants']} / {entry['n_trajectories']} "
                     f"| {paper} | " + " | ".join(cells) + " |")
    lines += ["", "| set | " + " | ".join(f"LSTM − {m}" for m in methods[1:]) + " |", "|" + " --- |" * len(methods)]
    for name, entry in sets.items():
        cells = [_interval(entry["lstm_minus"][m]) + (" *" if entry["lstm_minus"][m]["significant"] else "")
                 for m in methods[1:]]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "| l (samples) | l (s) | paper | LSTM | LSTM, participants (95 % CI) | reversed orientation "
              "| jumps > 1 rad (trajectories) | phase portrait (tuned) |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for samples, row in results["buffers"].items():
        paper = f"{PAPER_BUFFER[int(samples)]:.3f}" if int(samples) in PAPER_BUFFER else "—"
        lines.append(f"| {samples} | {row['seconds']:g} | {paper} | {row['lstm']:.4f} | {_interval(row['lstm_participants'])} "
                     f"| {row['reversed']} | {row.get('jumps', '—')} ({row.get('jump_trajectories', '—')}) | {row['phase_portrait']:.4f} |")
    return "\n".join(lines) + "\n"


def tuning_table(tuned: dict) -> str:
    """Markdown: each baseline's search space, its default's and its chosen point's ``val`` error."""
    lines = ["| baseline | search space (points) | default's val error | chosen | val error |",
             "| --- | --- | --- | --- | --- |"]
    for name, entry in tuned.items():
        space = "; ".join(f"{k} ∈ {v}" for k, v in entry["grid"].items())
        lines.append(f"| {name} | {space} ({len(entry['points'])}) | {entry['default_val_error']:.4f} "
                     f"| {entry['chosen']} | {entry['val_error']:.4f} |")
    return "\n".join(lines) + "\n"
