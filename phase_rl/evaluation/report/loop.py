"""Report part ``closed_loop``: every estimator in the same loop on the same fresh trials, on the
paper's ellipse and on human-like strokes, at two noise levels (docs/protocol.md, section 5)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import scipy.stats
import torch
from omegaconf import DictConfig, OmegaConf

from phase_rl.evaluation.closed_loop import (
    PAPER,
    paired_difference,
    trial_phase_errors,
    with_transforms,
)
from phase_rl.evaluation.dqn_eval import rollout, time_averaged_r, trial_env_config
from phase_rl.factories import make_env
from phase_rl.modules.qnet import SHIPPED_DIR, load_agent, shipped_checkpoint
from phase_rl.run import Run

log = logging.getLogger("phase_rl")

def agent_path(name: str) -> Path:
    """A checkpoint path, or a name under phase_rl/checkpoints (``agents/group1_seed11.pt``)."""
    path = Path(name)
    return path if path.is_absolute() or path.exists() else SHIPPED_DIR / name


def cell_config(cfg: DictConfig, run: Run, env_cfg: DictConfig, arm: str, motion: str, noise_mm: float,
                portrait: dict) -> DictConfig:
    """The run's config for one arm of one loop cell: the arm's chain, its motion and noise."""
    out = with_transforms(cfg, run, env_cfg, arm)
    out.transforms.motion.waveform = motion
    out.transforms.motion.noise = float(noise_mm)
    out.transforms.motion.noise_unit = "mm"
    out.transforms.baseline.parameters = OmegaConf.create(portrait)
    return out


def arm_trials(cfg: DictConfig, actor, seeds: list[int], trials: int, duration_s: float) -> dict:
    """⟨r⟩ per trial over every seed set (seed-major) and, for an estimating arm, the loop's
    phase error per trial (mean over valid samples)."""
    r, error = [], []
    for seed in seeds:
        env = make_env(cfg, batch_size=[trials], device=cfg.device, seed=int(seed))
        td = rollout(env, actor, duration_s, int(seed))
        r.append(time_averaged_r(td))
        if "phase_est" in td["next"].keys():
            error.append(trial_phase_errors(td["next"]))
    return {"r": torch.cat(r), "phase_error": torch.cat(error) if error else None}


def agent_in_group(cfg: DictConfig, group: str, checkpoint: Path):
    """The group's env config (episodes of the loop's duration) and the agent of ``checkpoint``."""
    env_cfg = trial_env_config(cfg, group, cfg.trainer.report.closed_loop.duration_s)
    return env_cfg, load_agent(checkpoint, actions=env_cfg.actions)


def paper_rows(cfg: DictConfig, run: Run, group: str) -> dict:
    """The paper's table for the shipped agent: ``paper_trials`` trials of seed ``paper_seed``,
    ellipse, σ = 0.1 mm, true vs LSTM-estimated phases, the paper's independent t-test."""
    lcfg = cfg.trainer.report.closed_loop
    env_cfg, actor = agent_in_group(cfg, group, shipped_checkpoint(group))
    seeds, trials, duration = [int(lcfg.paper_seed)], int(lcfg.paper_trials), float(lcfg.duration_s)
    true = arm_trials(cell_config(cfg, run, env_cfg, "true_phase", "ellipse", 0.1, {}), actor, seeds, trials, duration)
    est = arm_trials(cell_config(cfg, run, env_cfg, "estimated_phase", "ellipse", 0.1, {}), actor, seeds, trials, duration)
    return {"r_true": float(true["r"].mean()), "r_true_std": float(true["r"].std(unbiased=False)),
            "r_est": float(est["r"].mean()), "r_est_std": float(est["r"].std(unbiased=False)),
            "p_value": float(scipy.stats.ttest_ind(true["r"].numpy(), est["r"].numpy()).pvalue),
            "difference": paired_difference(true["r"], est["r"]), "phase_error": float(est["phase_error"].mean())}


def agent_cells(cfg: DictConfig, run: Run, group: str, checkpoint: Path, arms: list[str], portrait: dict) -> dict:
    """One agent: the true-phase arm and every (arm, motion, noise) cell on the protocol's seeds."""
    lcfg = cfg.trainer.report.closed_loop
    env_cfg, actor = agent_in_group(cfg, group, checkpoint)
    seeds, trials, duration = list(lcfg.seeds), int(lcfg.trials), float(lcfg.duration_s)
    true = arm_trials(cell_config(cfg, run, env_cfg, "true_phase", "ellipse", 0.1, portrait), actor, seeds, trials, duration)
    cells = {}
    for arm in arms:
        for motion in lcfg.motions:
            for noise in lcfg.noise_mm:
                out = arm_trials(cell_config(cfg, run, env_cfg, arm, motion, noise, portrait), actor, seeds, trials, duration)
                paired = paired_difference(true["r"], out["r"])
                cells[f"{arm}|{motion}|{noise:g}"] = {
                    "arm": arm, "motion": motion, "noise_mm": float(noise), "r_mean": float(out["r"].mean()),
                    "difference": paired, "significant": bool(paired["low"] > 0 or paired["high"] < 0),
                    "phase_error": float(out["phase_error"].mean()), "r_trials": out["r"].tolist(),
                }
                log.info("loop %s %s %s %s σ=%g mm: <r> %.4f, difference %+.4f (%+.4f to %+.4f), Δθ %.4f", group,
                         checkpoint.name, arm, motion, noise, out["r"].mean(), paired["mean"], paired["low"],
                         paired["high"], out["phase_error"].mean())
    return {"checkpoint": str(checkpoint), "r_true": float(true["r"].mean()), "r_true_trials": true["r"].tolist(),
            "cells": cells}


def spread(agents: list[dict]) -> dict:
    """Per cell that every agent ran: mean ± std over the agents of the paired difference's mean."""
    out = {}
    for key in set.intersection(*(set(a["cells"]) for a in agents)):
        values = np.array([a["cells"][key]["difference"]["mean"] for a in agents])
        out[key] = {"mean": float(values.mean()), "std": float(values.std()), "agents": len(values)}
    return out


def run_loop(cfg: DictConfig, run: Run, portrait: dict) -> dict:
    """Every group: the shipped agent in every arm and cell, the spread agents in the LSTM arm."""
    lcfg = cfg.trainer.report.closed_loop
    results = {"seeds": list(lcfg.seeds), "trials_per_seed": int(lcfg.trials), "duration_s": float(lcfg.duration_s),
               "paper_seed": int(lcfg.paper_seed), "paper_trials": int(lcfg.paper_trials),
               "phase_portrait_parameters": portrait, "groups": {}}
    for group in cfg.trainer.report.groups:
        shipped = agent_cells(cfg, run, group, shipped_checkpoint(group), list(lcfg.arms), portrait)
        others = [agent_cells(cfg, run, group, agent_path(name), ["estimated_phase"], portrait)
                  for name in lcfg.spread_agents.get(group, [])]
        results["groups"][group] = {"shipped": shipped, "spread_agents": others,
                                    "spread": spread([shipped, *others]), "paper_table": paper_rows(cfg, run, group)}
    return results


def loop_tables(results: dict) -> str:
    """Markdown: per group, the shipped agent's cells and the spread over agents."""
    lines = ["| group | arm | motion | σ (mm) | ⟨r⟩ | ⟨r⟩ − ⟨r⟩ true (95 % CI) | significant | Δθ̄ (rad) "
             "| all agents: mean ± std of the difference |", "|" + " --- |" * 9]
    for group, entry in results["groups"].items():
        shipped = entry["shipped"]
        lines.append(f"| {group} | true phases | — | — | {shipped['r_true']:.4f} | — | — | — | — |")
        for key, cell in shipped["cells"].items():
            d = cell["difference"]
            across = entry["spread"].get(key)
            spread_cell = f"{across['mean']:+.4f} ± {across['std']:.4f} ({across['agents']})" if across else "—"
            lines.append(f"| {group} | {cell['arm']} | {cell['motion']} | {cell['noise_mm']:g} | {cell['r_mean']:.4f} "
                         f"| {d['mean']:+.4f} ({d['low']:+.4f} to {d['high']:+.4f}) | {'yes' if cell['significant'] else 'no'} "
                         f"| {cell['phase_error']:.4f} | {spread_cell} |")
    lines += ["", "The paper's table (seed {seed}, {trials} trials, ellipse, σ = 0.1 mm, shipped agents):".format(
        seed=results.get("paper_seed", "—"), trials=results.get("paper_trials", "—")), "",
              "| group | paper ⟨r⟩ true vs est | ⟨r⟩ true | ⟨r⟩ estimated | p (t-test, independent) "
              "| paired difference (95 % CI) | paper Δθ̄ | Δθ̄ (rad) |", "|" + " --- |" * 8]
    for group, entry in results["groups"].items():
        row, paper = entry["paper_table"], PAPER.get(group, {})
        d = row["difference"]
        lines.append(f"| {group} | {paper.get('r_true', float('nan')):.4f} vs {paper.get('r_est', float('nan')):.4f} "
                     f"| {row['r_true']:.4f} ± {row['r_true_std']:.4f} | {row['r_est']:.4f} ± {row['r_est_std']:.4f} "
                     f"| {row['p_value']:.3f} | {d['mean']:+.4f} ({d['low']:+.4f} to {d['high']:+.4f}) "
                     f"| {paper.get('phase_error', float('nan')):.4f} | {row['phase_error']:.4f} |")
    return "\n".join(lines) + "\n"
