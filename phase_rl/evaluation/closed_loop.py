"""The paper's closed-loop experiment (stage ``closed_loop``).

For each group, the trained DQN agent runs ``trials`` x ``duration_s`` on fixed seeds twice:
once seeing the true phases of the simulation (``transforms=true_phase``), once seeing the
phases the LSTM estimates online from synthetic 3-D motion (``transforms=estimated_phase``).
Reported: <r> for both, Student's t-test for independent samples (the paper's), the phase
error in the loop (the paper's mean Delta theta), and, since the two runs of a trial share
its seed, the paired difference of <r> with its confidence interval (docs/results.md, section 4).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import scipy.stats
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

from phase_rl.factories import make_env
from phase_rl.modules.qnet import load_agent
from phase_rl.run import Run
from phase_rl.signal.circular import circular_error, set_summary
from phase_rl.evaluation.dqn_eval import (
    checkpoint_for,
    group_env_config,
    rollout,
    time_averaged_r,
    trial_env_config,
    with_env,
)

log = logging.getLogger("phase_rl")

PAPER = {
    "group1": {"r_true": 0.7976, "r_est": 0.7973, "phase_error": 0.0645},
    "group2": {"r_true": 0.4956, "r_est": 0.4962, "phase_error": 0.0922},
}


def with_transforms(cfg: DictConfig, run: Run, env_cfg: DictConfig, transforms: str) -> DictConfig:
    """``cfg`` with ``env_cfg`` as its env and the chain ``transforms``: the run's own
    ``transforms`` (overrides included) if it is that chain, else ``conf/transforms/<transforms>.yaml``.

    The estimator is ``transforms.checkpoint``, else the one this run trained, else the shipped one.
    """
    from phase_rl.config import group_option

    out = with_env(cfg, env_cfg)
    if out.transforms.name != transforms:
        out.transforms = OmegaConf.merge(out.transforms, group_option("transforms", transforms, "transforms"))
    if out.transforms.checkpoint is None:
        out.transforms.checkpoint = run.artifacts.get("estimator_checkpoint")
    return out


def loop_arms(cfg: DictConfig) -> dict[str, str]:
    """The two arms of the loop and their chains: the true phases, and the run's own chain if it
    estimates them (``transforms=estimated_phase_known_agent``, a chain of one's own), else
    ``estimated_phase``."""
    estimated = cfg.transforms.name if cfg.transforms.name != "true_phase" else "estimated_phase"
    return {"true_phase": "true_phase", "estimated_phase": estimated}


def group_rollouts(cfg: DictConfig, run: Run, group: str) -> dict:
    """The trials of ``group``'s agent (``cfg.trainer.dqn_eval``: trials, duration, seed), one
    rollout ``[trials, T]`` per arm of :func:`loop_arms`, on the same seeds."""
    ecfg = cfg.trainer.dqn_eval
    env_cfg = trial_env_config(cfg, group, ecfg.duration_s)
    actor = load_agent(checkpoint_for(cfg, run, group), actions=env_cfg.actions)
    rollouts = {}
    for arm, chain in loop_arms(cfg).items():
        env = make_env(with_transforms(cfg, run, env_cfg, chain), batch_size=[ecfg.trials], device=cfg.device, seed=ecfg.seed)
        rollouts[arm] = rollout(env, actor, ecfg.duration_s, ecfg.seed)
    return rollouts


def run_closed_loop(cfg: DictConfig, run: Run) -> None:
    ecfg = cfg.trainer.dqn_eval
    results, traces = {}, {}
    for group in ecfg.groups:
        rollouts = group_rollouts(cfg, run, group)
        r_true = time_averaged_r(rollouts["true_phase"])
        r_est = time_averaged_r(rollouts["estimated_phase"])
        per_trial_error = trial_phase_errors(rollouts["estimated_phase"]["next"])
        true_summary, est_summary, error_summary = set_summary(r_true), set_summary(r_est), set_summary(per_trial_error)
        p_value = float(scipy.stats.ttest_ind(r_true.numpy(), r_est.numpy()).pvalue)
        paired = paired_difference(r_true, r_est)
        results[group] = {
            "r_true_mean": true_summary["mean"], "r_true_std": true_summary["std"],
            "r_est_mean": est_summary["mean"], "r_est_std": est_summary["std"],
            "r_difference": est_summary["mean"] - true_summary["mean"],
            "p_value": p_value,
            "r_difference_ci95": [paired["low"], paired["high"]], "p_value_paired": paired["p_value"],
            "phase_error_mean": error_summary["mean"], "phase_error_std": error_summary["std"],
            "r_true_trials": r_true.tolist(), "r_est_trials": r_est.tolist(),
        }
        traces[group] = (rollouts, int(group_env_config(cfg, group).controlled))
        log.info(
            "closed loop %s: <r> true %.4f ± %.4f, estimated %.4f ± %.4f (p = %.3f; paired difference %+.4f, "
            "95 %% CI %+.4f to %+.4f), phase error %.4f rad",
            group, true_summary["mean"], true_summary["std"], est_summary["mean"], est_summary["std"],
            p_value, paired["mean"], paired["low"], paired["high"], error_summary["mean"],
        )
    run.record({"groups": results, "closed_loop": {
        "trials": ecfg.trials, "duration_s": ecfg.duration_s, "seed": ecfg.seed,
        "calibration_samples": cfg.transforms.calibration_samples, "paper": PAPER,
    }})
    table = closed_loop_table(results)
    run.path("closed_loop.md").write_text(table)
    print(table)
    for group, (rollouts, controlled) in traces.items():
        plot_closed_loop(rollouts, group, controlled, float(cfg.env.dt), run.path("figures", f"closed_loop_{group}.png"))


def trial_phase_errors(estimated: TensorDictBase) -> torch.Tensor:
    """The loop's phase error per trial ``[B]``: the circular error of ``phase_est`` against the
    true ``phase`` of a rollout's ``"next"`` samples ``[B, T]``, averaged where ``phase_est_valid``."""
    valid = estimated["phase_est_valid"]
    error = circular_error(estimated["phase_est"].double(), estimated["phase"].double())
    return torch.stack([error[i][valid[i]].mean() for i in range(error.shape[0])])


def paired_difference(r_true: torch.Tensor, r_est: torch.Tensor, confidence: float = 0.95) -> dict[str, float]:
    """What the estimated phases cost, trial by trial: the mean of ``r_est - r_true`` [trials],
    its ``confidence`` interval (``low``, ``high``) and the paired t-test's p (scipy.stats.ttest_rel).

    The two runs of a trial share its seed, so their difference is free of the trial-to-trial
    spread that the independent t-test carries. NaN where fewer than two trials, or differences
    that are all the same, leave the interval undefined.
    """
    difference = (r_est - r_true).double()
    mean = difference.mean().item() if difference.numel() else math.nan
    if difference.numel() < 2 or bool((difference == difference[0]).all()):
        return {"mean": mean, "low": math.nan, "high": math.nan, "p_value": math.nan}
    test = scipy.stats.ttest_rel(r_est.numpy(), r_true.numpy())
    interval = test.confidence_interval(confidence)
    return {"mean": mean, "low": float(interval.low), "high": float(interval.high), "p_value": float(test.pvalue)}


def closed_loop_table(results: dict) -> str:
    lines = [
        "| group | paper <r> true vs est | <r> true | <r> estimated | p (t-test) | paired difference (95 % CI) "
        "| paper phase error | phase error (rad) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for group, entry in results.items():
        paper = PAPER.get(group, {})
        paper_r = f"{paper['r_true']:.4f} vs {paper['r_est']:.4f}" if paper else "—"
        paper_e = f"{paper['phase_error']:.4f}" if paper else "—"
        low, high = entry["r_difference_ci95"]
        lines.append(
            f"| {group} | {paper_r} | {entry['r_true_mean']:.4f} ± {entry['r_true_std']:.4f} "
            f"| {entry['r_est_mean']:.4f} ± {entry['r_est_std']:.4f} | {entry['p_value']:.3f} "
            f"| {entry['r_difference']:+.4f} ({low:+.4f} to {high:+.4f}) | {paper_e} "
            f"| {entry['phase_error_mean']:.4f} ± {entry['phase_error_std']:.4f} |"
        )
    return "\n".join(lines) + "\n"


def plot_closed_loop(rollouts: dict, group: str, controlled: int, dt: float, path: Path) -> None:
    """The paper's figure: estimation error per oscillator, difference in r, omega_a, the 3-D motion."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    true, estimated = rollouts["true_phase"]["next"], rollouts["estimated_phase"]["next"]
    t = torch.arange(true["r"].shape[1]) * dt
    error = circular_error(estimated["phase_est"][0].double(), estimated["phase"][0].double())
    error[~estimated["phase_est_valid"][0]] = float("nan")
    fig = plt.figure(figsize=(11, 7))
    ax = fig.add_subplot(2, 2, 1)
    ax.plot(t, error, lw=0.6)
    ax.set(xlabel="time (s)", ylabel="|θ − θ̂| (rad)", title=f"{group}: estimation error per oscillator")
    ax = fig.add_subplot(2, 2, 2)
    ax.plot(t, estimated["r"][0, :, 0] - true["r"][0, :, 0], "C3", lw=0.8)
    ax.set(xlabel="time (s)", ylabel="r_est − r_true", title="difference in order parameter")
    ax = fig.add_subplot(2, 2, 3)
    ax.plot(t, true["omega"][0, :, controlled], "k", label="true phases")
    ax.plot(t, estimated["omega"][0, :, controlled], "C1", label="estimated phases")
    ax.set(xlabel="time (s)", ylabel="ω_a (rad/s)", title="control input")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(2, 2, 4, projection="3d")
    seconds = int(5 / dt)
    motion = estimated["position"][0, :seconds]
    for i, position in enumerate(motion.unbind(1)):
        ax.plot(*position.T.numpy(), lw=0.6, color=f"C{i % 10}")
    centre, span = motion.reshape(-1, 3).mean(0), (motion.reshape(-1, 3).amax(0) - motion.reshape(-1, 3).amin(0)).max() / 2
    ax.set(xlim=(centre[0] - span, centre[0] + span), ylim=(centre[1] - span, centre[1] + span),
           zlim=(centre[2] - span, centre[2] + span))  # equal scales: the motion is nearly a line
    ax.set(title="synthetic 3-D motion (5 s)", xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
