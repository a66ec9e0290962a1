"""Where the closed loop's phase error comes from: per oscillator and over time.

    python scripts/closed_loop_error.py [overrides ...]     # e.g. transforms.checkpoint=PATH

Runs the estimated-phase rollouts of ``+experiment=closed_loop`` (the shipped DQN agents,
5 trials x 30 s, seed 1000) and prints, per group, the mean estimation error of each
oscillator (the agent's last), of the first 5 s and of the rest, its course over the
first 10 s in 0.5 s bins, and the agent's own oscillator's error after 5 s by the frequency
the agent gives it (the share of the time in each 1 rad/s bin, and the error there). Last,
from 5 s to 1 s before the end, per oscillator: the estimate's error, how far the offline
ground truth of its synthetic motion (centre, PCA, Hilbert: ``phase_labels``, as the
estimator's training labels) is itself from the oscillator's phase, and the estimate's
distance to that ground truth.
"""

from __future__ import annotations

import sys
from types import SimpleNamespace

import torch
from hydra import compose, initialize_config_dir

import phase_rl.config  # noqa: F401 (registers the config schema)
from phase_rl.signal.circular import circular_error
from phase_rl.signal.labels import phase_labels
from phase_rl.train import CONF_DIR
from phase_rl.trainers.closed_loop import group_rollouts
from phase_rl.trainers.dqn_eval import group_env_config

RATE = 100


def main(overrides: list[str]) -> None:
    torch.set_num_threads(1)
    with initialize_config_dir(CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=closed_loop", *overrides])
    run = SimpleNamespace(artifacts={})  # no run directory: shipped or configured checkpoints only
    for group in cfg.trainer.dqn_eval.groups:
        steps = group_rollouts(cfg, run, group, chains=("estimated_phase",))["estimated_phase"]["next"]
        error = circular_error(steps["phase_est"].double(), steps["phase"].double())  # [trials, T, M]
        error = torch.where(steps["phase_est_valid"], error, torch.nan)
        start = 5 * RATE
        print(f"{group}: per oscillator {[round(float(e), 3) for e in error.nanmean((0, 1))]}; "
              f"first 5 s {float(error[:, :start].nanmean()):.3f}, after {float(error[:, start:].nanmean()):.3f} rad")
        course = [round(float(error[:, t : t + RATE // 2].nanmean()), 3) for t in range(0, 10 * RATE, RATE // 2)]
        print(f"  first 10 s, per 0.5 s: {course}")
        controlled = int(group_env_config(cfg, group).controlled)
        agent_error = error[:, start:, controlled].flatten()
        omega = steps["omega"][:, start:, controlled].flatten()
        bins = []
        for low in range(0, 9):
            inside = (omega >= low) & (omega < low + 1)
            if inside.any():
                bins.append(f"{low}-{low + 1}: {float(inside.double().mean()):.3f} / {float(agent_error[inside].nanmean()):.3f}")
        print(f"  agent's own oscillator after 5 s, by its frequency (rad/s: time share / error): {'; '.join(bins)}")
        labels = phase_labels(steps["position"].double().transpose(1, 2), RATE).transpose(1, 2)  # [trials, T, M]
        scored = slice(start, -RATE)  # (the labels' last second is at their Hilbert edge)
        for name, e in (("the estimate against the phase", error),  # (every estimate is valid after 5 s)
                        ("the offline labels of the motion against the phase", circular_error(labels, steps["phase"].double())),
                        ("the estimate against those labels", circular_error(steps["phase_est"].double(), labels))):
            print(f"  {name}, 5 s to 1 s before the end, per oscillator: "
                  f"{[round(float(x), 3) for x in e[:, scored].mean((0, 1))]}")


if __name__ == "__main__":
    main(sys.argv[1:])
