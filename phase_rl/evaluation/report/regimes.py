"""Report part ``regimes``: the Kuramoto network's topology and coupling normalisation, each with
a DQN trained in it (docs/protocol.md, section 7). Validation seeds: this table decides."""

from __future__ import annotations

import logging

from omegaconf import DictConfig

from phase_rl.evaluation.closed_loop import paired_difference
from phase_rl.evaluation.controllers import baseline_env_config, baseline_policy
from phase_rl.evaluation.dqn_eval import trial_env_config
from phase_rl.evaluation.report.control import policy_r
from phase_rl.evaluation.report.loop import agent_path
from phase_rl.modules.qnet import load_agent

log = logging.getLogger("phase_rl")

PAPER_R = {"group1": 0.7976, "group2": 0.4956}
SHIPPED_DIVISOR = 7  # the group files' per-edge coupling is K / 7


def regime_env(cfg: DictConfig, group: str, regime: DictConfig, duration_s: float) -> DictConfig:
    """The group's env with the regime's adjacency and per-edge coupling K / divisor."""
    env_cfg = trial_env_config(cfg, group, duration_s)
    total = float(env_cfg.coupling) * SHIPPED_DIVISOR  # K
    env_cfg.adjacency = str(regime.adjacency)
    env_cfg.coupling = total / float(regime.divisor)
    return env_cfg


def run_regimes(cfg: DictConfig) -> dict:
    """Per regime and group: ⟨r⟩ of no agent, the fixed agent and the regime's DQN, and DQN − fixed."""
    rcfg, duration = cfg.trainer.report.regimes, float(cfg.trainer.report.closed_loop.duration_s)
    seeds, trials = list(rcfg.seeds), int(rcfg.trials)
    results = {}
    for name, regime in rcfg.regimes.items():
        results[name] = {"adjacency": str(regime.adjacency), "divisor": float(regime.divisor), "groups": {}}
        for group in cfg.trainer.report.groups:
            env_cfg = regime_env(cfg, group, regime, duration)
            entry = {"coupling": float(env_cfg.coupling)}
            for baseline in ("no_agent", "fixed"):
                variant = baseline_env_config(env_cfg, baseline)
                r = policy_r(cfg, variant, baseline_policy(baseline, variant), seeds, trials, duration,
                             others_only=baseline == "no_agent")
                entry[baseline] = r
            actor = load_agent(agent_path(str(regime.agents[group])), actions=env_cfg.actions)
            dqn = policy_r(cfg, env_cfg, actor, seeds, trials, duration)
            paired = paired_difference(entry["fixed"], dqn)
            results[name]["groups"][group] = {
                "coupling": entry["coupling"], "no_agent": float(entry["no_agent"].mean()),
                "fixed": float(entry["fixed"].mean()), "dqn": float(dqn.mean()), "dqn_minus_fixed": paired,
                "paper_distance": abs(float(dqn.mean()) - PAPER_R.get(group, float("nan"))),
            }
            log.info("regime %s %s: no agent %.4f, fixed %.4f, DQN %.4f (DQN − fixed %+.4f)", name, group,
                     entry["no_agent"].mean(), entry["fixed"].mean(), dqn.mean(), paired["mean"])
    return {"regimes": results, "seeds": seeds, "trials_per_seed": trials, "decision": decide(results)}


def decide(results: dict) -> dict:
    """The protocol's rule: the ring stays unless a regime's DQN is closer to the paper's ⟨r⟩ in
    every group and beats the fixed agent beyond its 95 % interval in every group."""
    current = results.get("ring")
    if current is None:
        return {"default": None, "why": "no ring regime in the table"}
    for name, entry in results.items():
        if name == "ring":
            continue
        groups = entry["groups"]
        closer = all(groups[g]["paper_distance"] < current["groups"][g]["paper_distance"] for g in groups)
        beats = all(groups[g]["dqn_minus_fixed"]["low"] > 0 for g in groups)
        if closer and beats:
            return {"default": name, "why": "closer to the paper's <r> in every group and beats the fixed agent"}
    return {"default": "ring", "why": "no other regime is closer to the paper's <r> in every group while its DQN "
                                      "beats the fixed agent in every group"}


def regime_tables(results: dict) -> str:
    lines = ["| regime | adjacency | per-edge coupling | group | paper ⟨r⟩ (DQN) | no agent | fixed agent | DQN "
             "| DQN − fixed (95 % CI) |", "|" + " --- |" * 9]
    for name, entry in results["regimes"].items():
        for group, g in entry["groups"].items():
            d = g["dqn_minus_fixed"]
            lines.append(f"| {name} | {entry['adjacency']} | K/{entry['divisor']:g} = {g['coupling']:.4f} | {group} "
                         f"| {PAPER_R.get(group, float('nan')):.4f} | {g['no_agent']:.4f} | {g['fixed']:.4f} | {g['dqn']:.4f} "
                         f"| {d['mean']:+.4f} ({d['low']:+.4f} to {d['high']:+.4f}) |")
    decision = results["decision"]
    lines += ["", f"Default by the protocol's rule: **{decision['default']}** ({decision['why']})."]
    return "\n".join(lines) + "\n"
