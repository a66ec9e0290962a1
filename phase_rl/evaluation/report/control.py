"""Report part ``control``: the phase-locking agent tuned on validation seeds, then the DQN
against every control baseline on the fresh seeds, true phases (docs/protocol.md, section 6)."""

from __future__ import annotations

import logging

import torch
from omegaconf import DictConfig

from phase_rl.evaluation.closed_loop import paired_difference
from phase_rl.evaluation.controllers import baseline_env_config, baseline_policy
from phase_rl.evaluation.dqn_eval import (
    rollout,
    time_averaged_r,
    trial_env_config,
    with_env,
)
from phase_rl.factories import make_env
from phase_rl.modules.qnet import load_agent, shipped_checkpoint

log = logging.getLogger("phase_rl")

BASELINES = ("no_agent", "fixed", "kuramoto", "phase_locking")


def policy_r(cfg: DictConfig, env_cfg: DictConfig, policy, seeds: list[int], trials: int, duration_s: float,
             others_only: bool = False) -> torch.Tensor:
    """⟨r⟩ per trial of ``policy`` in ``env_cfg`` over the seed sets (seed-major)."""
    out = []
    for seed in seeds:
        env = make_env(with_env(cfg, env_cfg), batch_size=[trials], device=cfg.device, seed=int(seed))
        td = rollout(env, policy, duration_s, int(seed))
        out.append(time_averaged_r(td, others_only=others_only, controlled=int(env_cfg.controlled)))
    return torch.cat(out)


def tune_phase_locking(cfg: DictConfig, env_cfg: DictConfig) -> dict:
    """⟨r⟩ of every (K, τ) on the validation seeds; the best one."""
    ccfg, duration = cfg.trainer.report.control, float(cfg.trainer.report.closed_loop.duration_s)
    variant = baseline_env_config(env_cfg, "phase_locking")
    points = []
    for gain in ccfg.gains:
        for tau in ccfg.taus_s:
            policy = baseline_policy("phase_locking", variant, gain=float(gain), tau_s=float(tau))
            r = policy_r(cfg, variant, policy, list(ccfg.validation_seeds), int(ccfg.validation_trials), duration)
            points.append({"gain": float(gain), "tau_s": float(tau), "val_r": float(r.mean())})
            log.info("tune phase locking K=%g τ=%g s: val <r> %.4f", gain, tau, r.mean())
    best = max(points, key=lambda p: p["val_r"])
    return {"points": points, "chosen": {"gain": best["gain"], "tau_s": best["tau_s"]}, "val_r": best["val_r"]}


def run_control(cfg: DictConfig) -> dict:
    """Per group: the tuning and the test of the shipped DQN against each baseline, paired."""
    lcfg = cfg.trainer.report.closed_loop
    seeds, trials, duration = list(lcfg.seeds), int(lcfg.trials), float(lcfg.duration_s)
    results = {}
    for group in cfg.trainer.report.groups:
        env_cfg = trial_env_config(cfg, group, duration)
        tuning = tune_phase_locking(cfg, env_cfg)
        actor = load_agent(shipped_checkpoint(group), actions=env_cfg.actions)
        dqn = policy_r(cfg, env_cfg, actor, seeds, trials, duration)
        entry = {"tuning": tuning, "dqn": float(dqn.mean()), "baselines": {}}
        for name in BASELINES:
            variant = baseline_env_config(env_cfg, name)
            gains = tuning["chosen"] if name == "phase_locking" else {}
            policy = baseline_policy(name, variant, **gains)
            r = policy_r(cfg, variant, policy, seeds, trials, duration, others_only=name == "no_agent")
            paired = paired_difference(r, dqn)  # DQN - baseline
            entry["baselines"][name] = {"r": float(r.mean()), "dqn_minus": paired,
                                        "significant": bool(paired["low"] > 0 or paired["high"] < 0)}
            log.info("control %s %s: <r> %.4f, DQN − it %+.4f (%+.4f to %+.4f)", group, name, r.mean(),
                     paired["mean"], paired["low"], paired["high"])
        results[group] = entry
    return {"groups": results, "seeds": seeds, "trials_per_seed": trials}


def control_tables(results: dict) -> str:
    lines = ["| group | agent | ⟨r⟩ | DQN − agent (95 % CI) | significant |", "| --- | --- | --- | --- | --- |"]
    for group, entry in results["groups"].items():
        lines.append(f"| {group} | DQN (shipped) | {entry['dqn']:.4f} | — | — |")
        for name, b in entry["baselines"].items():
            d = b["dqn_minus"]
            label = name if name != "phase_locking" else (f"phase locking (K = {entry['tuning']['chosen']['gain']:g}, "
                                                          f"τ = {entry['tuning']['chosen']['tau_s']:g} s)")
            lines.append(f"| {group} | {label} | {b['r']:.4f} | {d['mean']:+.4f} ({d['low']:+.4f} to {d['high']:+.4f}) "
                         f"| {'yes' if b['significant'] else 'no'} |")
    lines += ["", *tuning_grid(results)]
    return "\n".join(lines) + "\n"


def tuning_grid(results: dict) -> list[str]:
    """Markdown rows: the phase-locking search, validation ⟨r⟩ per gain (rows) and τ (columns); **bold**: chosen."""
    taus = sorted({p["tau_s"] for entry in results["groups"].values() for p in entry["tuning"]["points"]})
    lines = ["| group | K (rad/s per rad) | " + " | ".join(f"τ = {tau:g} s" for tau in taus) + " |",
             "|" + " --- |" * (2 + len(taus))]
    for group, entry in results["groups"].items():
        chosen = entry["tuning"]["chosen"]
        for gain in sorted({p["gain"] for p in entry["tuning"]["points"]}):
            cells = []
            for tau in taus:
                point = next((p for p in entry["tuning"]["points"] if p["gain"] == gain and p["tau_s"] == tau), None)
                text = f"{point['val_r']:.4f}" if point else "—"
                cells.append(f"**{text}**" if chosen == {"gain": gain, "tau_s": tau} else text)
            lines.append(f"| {group} | {gain:g} | " + " | ".join(cells) + " |")
    return lines
