"""The ``condition_budget`` stage: the estimator's error by condition of the motion (issue 29, item 4).

Each trajectory of a set is tagged with the conditions its generator drew
(``Trajectory.extra``: phase_rl/data/synthetic.py, phase_rl/data/out_of_family.py) and the
error is reported per condition, one family at a time: amplitude (finger <= 40 mm peak to
peak, middle, arm >= 300 mm), frequency (the trajectory's mean cycles per second, holds
included), dwell at the turning points, a stop, a change of tempo, a diagonal axis,
hesitations (``ood``), and ``plain`` (none of the set's nuisances).

Scoring, as the report's buffer table scores (docs/protocol.md, section 3): each estimator
runs online (:func:`phase_rl.serving.recording.estimate_recording`, the streaming step's phases)
after a calibration buffer of ``calibration_samples`` (the buffer's samples withheld), and is
scored from ``trainer.evaluation.score_from_s`` after the buffer to ``score_edge_s`` before the
end, on seen samples, against the offline PCA + Hilbert labels; mean circular error per
trajectory; per cell the mean over participants with its participant-clustered 95 % bootstrap
interval (:func:`phase_rl.evaluation.statistics.cluster_bootstrap`) and, for a second
estimator, the paired difference (it minus the first) with its interval.

While the hand is still (a stop) its phase is undefined: the stop's samples are left out of
every cell and scored apart, "stopped: still samples" (against the labels, which interpolate
through the stop), as is the recovery, "stopped: after resuming" (the first ``after_stop_s``
once it moves again). The holds at the turning points stay in: the phase there is a reversal.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from phase_rl.data.dataset import load_dataset, split_dataset
from phase_rl.data.out_of_family import generate_out_of_family
from phase_rl.data.trajectory import Trajectory
from phase_rl.data.windows import LabelledBatch
from phase_rl.errors import PhaseRLError
from phase_rl.evaluation.estimator_eval import checkpoint_to_evaluate
from phase_rl.evaluation.report.estimators import participants
from phase_rl.evaluation.statistics import cluster_bootstrap
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.run import Run
from phase_rl.serving.recording import estimate_recording
from phase_rl.signal.circular import (
    circular_error,
    orientation_free_error,
    per_trajectory_error,
)

log = logging.getLogger("phase_rl")

DIAGONAL_BALANCE = 0.8  # an axis is diagonal when its second-largest lab component is >= this share of its largest
STILL, AFTER = "stopped: still samples", "stopped: after resuming"
PROTOCOL = "all samples, stops included (protocol §3)"
Predicate = Callable[[dict], bool]


def axis_balance(axis) -> float:
    """The second-largest absolute lab component of a unit ``axis`` over its largest."""
    magnitudes = np.sort(np.abs(np.asarray(axis, dtype=np.float64)))
    return float(magnitudes[-2] / magnitudes[-1])


def is_diagonal(extra: dict) -> bool:
    """The generator's diagonal flag where it draws one, else the balance of the recorded axis."""
    return bool(extra["diagonal"]) if "diagonal" in extra else axis_balance(extra["axis"]) >= DIAGONAL_BALANCE


def _hesitation_rate(extra: dict) -> float:
    return extra["hesitations"] / extra["duration_s"] * 10.0


#: family -> (the tag it needs, its conditions: name -> predicate on Trajectory.extra)
FAMILIES: dict[str, tuple[str, dict[str, Predicate]]] = {
    "amplitude": ("amplitude_mm_pp", {
        "finger (<= 40 mm pp)": lambda e: e["amplitude_mm_pp"] <= 40.0,
        "middle (40-300 mm pp)": lambda e: 40.0 < e["amplitude_mm_pp"] < 300.0,
        "arm (>= 300 mm pp)": lambda e: e["amplitude_mm_pp"] >= 300.0}),
    "frequency": ("frequency_hz", {
        "< 0.5 Hz": lambda e: e["frequency_hz"] < 0.5,
        "0.5-1 Hz": lambda e: 0.5 <= e["frequency_hz"] < 1.0,
        ">= 1 Hz": lambda e: e["frequency_hz"] >= 1.0}),
    "dwell at the turning points": ("turn_dwell_s", {
        "none (< 0.05 s)": lambda e: e["turn_dwell_s"] < 0.05,
        "short (0.05-0.4 s)": lambda e: 0.05 <= e["turn_dwell_s"] < 0.4,
        "long (>= 0.4 s)": lambda e: e["turn_dwell_s"] >= 0.4}),
    "stop": ("stops", {
        "with a stop: moving samples": lambda e: bool(e["stops"]),
        "without a stop": lambda e: not e["stops"]}),
    "tempo": ("speed_change", {
        "speed change": lambda e: e["speed_change"] != 1.0,
        "steady tempo": lambda e: e["speed_change"] == 1.0}),
    "axis": ("axis", {
        "diagonal": is_diagonal,
        "not diagonal": lambda e: not is_diagonal(e)}),
    "hesitations": ("hesitations", {
        "< 2 per 10 s": lambda e: _hesitation_rate(e) < 2.0,
        ">= 2 per 10 s": lambda e: _hesitation_rate(e) >= 2.0}),
}


def plain(extra: dict) -> bool:
    """None of the nuisances the trajectory's generator draws: no dwell to speak of, no stop, a
    steady tempo, an axis that is not diagonal (amplitude and frequency are not nuisances)."""
    return (extra["turn_dwell_s"] < 0.05 and not extra.get("stops") and extra.get("speed_change", 1.0) == 1.0
            and not is_diagonal(extra))


def conditions(trajectories: list[Trajectory]) -> dict[str, dict[str, np.ndarray]]:
    """family -> condition -> member flags ``[N]``, for every family whose tag all trajectories carry;
    ``all`` first, then ``plain`` (where the tags it reads are there)."""
    extras = [dict(t.extra, duration_s=t.duration) for t in trajectories]
    out = {"all": {"all": np.ones(len(extras), dtype=bool)}}
    if all("turn_dwell_s" in e and ("diagonal" in e or "axis" in e) for e in extras):
        out["plain"] = {"plain": np.array([plain(e) for e in extras])}
    for family, (tag, members) in FAMILIES.items():
        if all(tag in e for e in extras):
            out[family] = {name: np.array([predicate(e) for e in extras]) for name, predicate in members.items()}
    return out


def stop_masks(trajectories: list[Trajectory], length: int, after_samples: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``[N, T]`` flags of the samples of every stop (``extra["stops"]``: [start, length]) and of
    the ``after_samples`` that follow each."""
    still = torch.zeros(len(trajectories), length, dtype=torch.bool)
    after = torch.zeros_like(still)
    for row, trajectory in enumerate(trajectories):
        for start, samples in trajectory.extra.get("stops", []):
            still[row, start : start + samples] = True
            after[row, start + samples : start + samples + after_samples] = True
    return still, after & ~still


def budget_sets(cfg: DictConfig) -> dict[str, list[Trajectory]]:
    """The sets of ``condition_budget.sets``: ``val`` and ``test`` (the run's data's splits), ``ood``."""
    bcfg = cfg.condition_budget
    splits = split_dataset(load_dataset(cfg.data), cfg.data.split) if {"val", "test"} & set(bcfg.sets) else {}
    sets = {}
    for name in bcfg.sets:
        if name in ("val", "test"):
            sets[name] = splits[name]
        else:
            sets["ood"] = generate_out_of_family(OmegaConf.to_object(bcfg.ood))
        if bcfg.max_trajectories:
            sets[name] = sets[name][: bcfg.max_trajectories]
        if not sets[name]:
            raise PhaseRLError(f"condition_budget.sets: the set {name!r} has no trajectory")
    return sets


def trajectory_errors(estimator: TrainedEstimator, batch: LabelledBatch, masks: dict[str, torch.Tensor],
                      calibration_samples: int | None) -> dict[str, np.ndarray]:
    """Per mask name, the estimator's mean circular error per trajectory ``[N]`` on those samples,
    in the orientation it chose (:func:`orientation_free_error` over the ``moving`` samples, one
    choice per trajectory for all its masks), ``protocol`` ``[N]``: the protocol's score, over every
    scored sample (moving and still) in the orientation that fits them best, and ``reversed``
    ``[N]``: where the chosen orientation is labels + pi."""
    phases = estimate_recording(estimator, batch.positions, calibration_samples)[0].double()
    _, reversed_ = orientation_free_error(phases, batch.labels, masks["moving"])
    error = circular_error(phases, batch.labels + math.pi * reversed_.double().unsqueeze(-1))
    protocol, _ = orientation_free_error(phases, batch.labels, masks["moving"] | masks["still"])
    return {**{name: per_trajectory_error(error, mask).numpy() for name, mask in masks.items()},
            "protocol": protocol.numpy(), "reversed": reversed_.numpy()}


def scoring_masks(cfg: DictConfig, trajectories: list[Trajectory], batch: LabelledBatch) -> dict[str, torch.Tensor]:
    """``moving`` (the scored samples but the stops'), ``still`` and ``after`` (resuming)."""
    bcfg, evaluation = cfg.condition_budget, cfg.trainer.evaluation
    buffer_s = (bcfg.calibration_samples or 0) / batch.rate
    scored = batch.scoring_mask(buffer_s + float(evaluation.score_from_s), float(evaluation.score_edge_s))
    still, after = stop_masks(trajectories, batch.positions.shape[1], int(round(bcfg.after_stop_s * batch.rate)))
    return {"moving": scored & ~still, "still": scored & still, "after": scored & after}


def budget_checkpoints(cfg: DictConfig, run: Run) -> dict[str, str | None]:
    """Name -> checkpoint path (None: the shipped one) of every estimator to score, in order."""
    names = [str(n) for n in cfg.condition_budget.checkpoints] or [checkpoint_to_evaluate(cfg, run) or "shipped"]
    if len(set(names)) != len(names):
        raise PhaseRLError(f"condition_budget.checkpoints: repeated entries in {names}")
    paths: dict[str, str | None] = {}
    for name in names:
        if name == "shipped":
            paths[name] = None
        elif name == "trained":
            if "estimator_checkpoint" not in run.artifacts:
                raise PhaseRLError("condition_budget.checkpoints: 'trained' is this run's estimator; no stage before trained one")
            paths[name] = str(run.artifacts["estimator_checkpoint"])
        elif not Path(name).is_file():
            raise PhaseRLError(f"condition_budget.checkpoints: {name}: no such checkpoint file")
        else:
            paths[name] = name
    return paths


def score_cell(errors: dict[str, np.ndarray], member: np.ndarray, clusters: list[str], resamples: int,
               reversed_: dict[str, np.ndarray]) -> dict:
    """One cell: each estimator's error over the ``member`` trajectories (participant means, clustered
    interval; how many it scored reversed) and the paired differences of the others from the first."""
    names = list(errors)
    groups = [c for c, m in zip(clusters, member) if m]
    cell = {"n_trajectories": int(member.sum()), "n_participants": len(set(groups)),
            "estimators": {n: cluster_bootstrap(errors[n][member], groups, resamples) for n in names},
            "minus_" + names[0]: {}}
    for name in names:  # the buffer fitted the axis with the other sign than the labels' convention
        cell["estimators"][name]["reversed"] = int(reversed_[name][member].sum())
    for name in names[1:]:
        cell["minus_" + names[0]][name] = cluster_bootstrap(errors[name][member] - errors[names[0]][member], groups, resamples)
    return cell


def score_budget_set(cfg: DictConfig, trajectories: list[Trajectory], estimators: dict[str, TrainedEstimator]) -> dict:
    """Every cell of one set: the families of :func:`conditions` on the moving samples, then the stop's samples."""
    bcfg = cfg.condition_budget
    batch = LabelledBatch.from_trajectories(trajectories)
    masks = scoring_masks(cfg, trajectories, batch)
    errors = {name: trajectory_errors(e, batch, masks, bcfg.calibration_samples) for name, e in estimators.items()}
    clusters, resamples = participants(trajectories), int(bcfg.resamples)
    flips = {name: e["reversed"] for name, e in errors.items()}
    moving = {name: e["moving"] for name, e in errors.items()}
    cells = []
    for family, members in conditions(trajectories).items():
        for condition, member in members.items():
            cells.append({"family": family, "condition": condition, **score_cell(moving, member, clusters, resamples, flips)})
        if family == "all":  # every scored sample, the stops' included: the protocol's score (§3)
            scored = {name: e["protocol"] for name, e in errors.items()}
            cells.append({"family": "all", "condition": PROTOCOL, **score_cell(scored, members["all"], clusters, resamples, flips)})
        if family == "stop":
            stopped = members["with a stop: moving samples"]
            for condition, key in ((STILL, "still"), (AFTER, "after")):
                values = {name: e[key] for name, e in errors.items()}
                cells.append({"family": family, "condition": condition, **score_cell(values, stopped, clusters, resamples, flips)})
    return {"n_trajectories": len(trajectories), "n_participants": len(set(clusters)), "cells": cells}


def _interval(entry: dict) -> str:
    if not np.isfinite(entry["mean"]):
        return "—"
    reversed_axis = f", {entry['reversed']} reversed" if entry.get("reversed") else ""
    return f"{entry['mean']:.4f} ({entry['low']:.4f} to {entry['high']:.4f}{reversed_axis})"


def budget_table(results: dict) -> str:
    """Markdown: per set, each cell's trajectories and participants, each estimator's error and the differences."""
    names = results["checkpoints"]
    header = ["family", "condition", "trajectories / participants", *names, *(f"{n} − {names[0]}" for n in names[1:])]
    buffer = results["calibration_samples"]
    out = [f"Mean circular error (rad) over participants with its participant-clustered 95 % interval, online after a "
           f"calibration buffer of {buffer if buffer else 'the whole trajectory'}{' samples' if buffer else ''}; "
           "the stops' samples are scored apart; * : the difference's interval excludes 0.", ""]
    for set_name, entry in results["sets"].items():
        out += [f"### {set_name} ({entry['n_participants']} participants, {entry['n_trajectories']} trajectories)", "",
                "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
        for cell in entry["cells"]:
            cells = [_interval(cell["estimators"][n]) for n in names]
            cells += [_interval(d) + (" *" if d["significant"] else "") for d in cell["minus_" + names[0]].values()]
            out.append(f"| {cell['family']} | {cell['condition']} | {cell['n_trajectories']} / {cell['n_participants']} | "
                       + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def plot_budget(results: dict, path: Path) -> None:
    """Per set, each cell's error by estimator: bars with their 95 % intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names, sets = results["checkpoints"], results["sets"]
    rows = max(len(entry["cells"]) for entry in sets.values())
    fig, axes = plt.subplots(1, len(sets), figsize=(6 * len(sets), 0.3 * rows + 1.5), squeeze=False)
    height = 0.8 / len(names)
    for ax, (set_name, entry) in zip(axes[0], sets.items()):
        labels = [f"{c['family']}: {c['condition']}" for c in entry["cells"]]
        for k, name in enumerate(names):
            stats = [c["estimators"][name] for c in entry["cells"]]
            mean = np.array([s["mean"] for s in stats])
            spread = np.array([[s["mean"] - s["low"] for s in stats], [s["high"] - s["mean"] for s in stats]])
            ax.barh(np.arange(len(stats)) + k * height, mean, height=height, xerr=spread, capsize=2, label=name)
        ax.set_yticks(np.arange(len(labels)) + 0.4 - height / 2, labels, fontsize=7)
        ax.invert_yaxis()
        ax.set(xlabel="mean circular error (rad), 95 % interval", title=set_name)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def check_budget_config(cfg: DictConfig) -> None:
    bcfg = cfg.condition_budget
    if bcfg.calibration_samples is not None and bcfg.calibration_samples < 1:
        raise PhaseRLError(f"condition_budget.calibration_samples: must be >= 1 or null, got {bcfg.calibration_samples}")
    if bcfg.after_stop_s < 0:
        raise PhaseRLError(f"condition_budget.after_stop_s: must be >= 0, got {bcfg.after_stop_s}")
    if {"val", "test"} & set(bcfg.sets) and cfg.data.source != "synthetic":
        raise PhaseRLError(f"data.source: the val and test sets' condition tags come from the synthetic generator, "
                           f"got {cfg.data.source!r}")


def evaluate_condition_budget(cfg: DictConfig, run: Run) -> dict:
    """The ``condition_budget`` stage: results.json ``condition_budget`` (also condition_budget.json),
    condition_budget.md and figures/condition_budget.png."""
    check_budget_config(cfg)
    paths = budget_checkpoints(cfg, run)
    estimators = {name: TrainedEstimator.load(path) for name, path in paths.items()}
    results = {"checkpoints": list(paths), "paths": {n: p or "shipped" for n, p in paths.items()},
               "calibration_samples": cfg.condition_budget.calibration_samples, "sets": {}}
    for set_name, trajectories in budget_sets(cfg).items():
        rates = {e.rate for e in estimators.values()} | {t.rate for t in trajectories}
        if len(rates) > 1:
            raise PhaseRLError(f"condition_budget.sets: {set_name} at {sorted(rates)} Hz: the estimators and the set differ")
        results["sets"][set_name] = entry = score_budget_set(cfg, trajectories, estimators)
        log.info("condition budget, %s: %s", set_name, ", ".join(
            f"{n} {entry['cells'][0]['estimators'][n]['mean']:.4f}" for n in paths))
    run.record({"condition_budget": results})
    run.path("condition_budget.json").write_text(json.dumps(results, indent=2) + "\n")
    table = budget_table(results)
    run.path("condition_budget.md").write_text(table)
    print(table)
    if cfg.condition_budget.figure:
        plot_budget(results, run.path("figures", "condition_budget.png"))
    return results
