"""Pool the trials of several closed-loop runs: what the estimated phases cost, over all of them.

    python scripts/pooled_difference.py RUN_DIR [RUN_DIR ...] [--against RUN_DIR ...]

Each RUN_DIR is the run directory of ``+experiment=closed_loop`` (its ``results.json``), e.g.
three seed sets of ``trainer.dqn_eval.trials=50``. Per group it prints the paired difference
r_est − r_true over the pooled trials (mean ± standard error, 95 % interval, median, paired
t-test's p; ``paired_difference``) and the pooled ⟨r⟩ with the true phases. With
``--against``, the runs of another agent on the same seeds: the change in ⟨r⟩ true and in the
cost, trial by trial (mean ± standard error).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

from phase_rl.trainers.closed_loop import paired_difference


def pooled_trials(run_dirs: list[Path]) -> dict[str, dict[str, torch.Tensor]]:
    """group -> {"r_true", "r_est"} [trials], the runs' trials concatenated in order."""
    pooled: dict[str, dict[str, list[float]]] = {}
    for run_dir in run_dirs:
        path = run_dir / "results.json"
        try:
            groups = {g: (e["r_true_trials"], e["r_est_trials"]) for g, e in json.loads(path.read_text())["groups"].items()}
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as error:
            sys.exit(f"error: {path}: not the results of a closed-loop run ({type(error).__name__}: {error})")
        for group, (r_true, r_est) in groups.items():
            trials = pooled.setdefault(group, {"r_true": [], "r_est": []})
            trials["r_true"] += r_true
            trials["r_est"] += r_est
    return {g: {k: torch.tensor(v, dtype=torch.float64) for k, v in t.items()} for g, t in pooled.items()}


def standard_error(values: torch.Tensor) -> float:
    return values.std().item() / math.sqrt(values.numel())


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--against", nargs="+", type=Path, default=[], help="another agent's runs on the same seeds")
    args = parser.parse_args(argv)
    runs, other = pooled_trials(args.runs), pooled_trials(args.against) if args.against else {}
    for group, trials in runs.items():
        cost = trials["r_est"] - trials["r_true"]
        paired = paired_difference(trials["r_true"], trials["r_est"])
        print(f"{group}: {cost.numel()} trials, <r> true {trials['r_true'].mean():.4f}; paired difference "
              f"{paired['mean']:+.4f} ± {standard_error(cost):.4f} (95 % CI {paired['low']:+.4f} to {paired['high']:+.4f}), "
              f"median {cost.median():+.4f}, p {paired['p_value']:.3g}")
        if group in other:
            base = other[group]
            if base["r_true"].numel() != cost.numel():
                sys.exit(f"error: --against: {group} has {base['r_true'].numel()} trials, not {cost.numel()}")
            base_cost = base["r_est"] - base["r_true"]
            gain_true, gain_cost = trials["r_true"] - base["r_true"], cost - base_cost
            print(f"  against the other runs: <r> true {gain_true.mean():+.4f} ± {standard_error(gain_true):.4f}, "
                  f"cost {base_cost.mean():+.4f} -> {cost.mean():+.4f} (change {gain_cost.mean():+.4f} ± "
                  f"{standard_error(gain_cost):.4f})")


if __name__ == "__main__":
    main(sys.argv[1:])
