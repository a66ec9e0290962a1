"""Report part ``agent_replay``: every policy joins groups of the fresh test protocol's coupled
trials, 7 participants each (the ``agent_replay`` stage, docs/agent.md). The replayed
participants do not react to the agent: this measures how well it follows a group."""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from phase_rl.evaluation.agent_replay import replay_table, run_agent_replay
from phase_rl.run import Run


def replay_config(cfg: DictConfig, folder: Path) -> DictConfig:
    """The run's config with the fresh test protocol's coupled groups of 7, and the phase-locking
    agent's gain and time constant as the control part tuned them for the agent's group."""
    out = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True, enum_to_str=True))
    out.data.synthetic = OmegaConf.merge(out.data.synthetic, cfg.trainer.report.estimators.test_data,
                                         {"participants": 7, "conditions": ["coupled"]})
    replay = out.trainer.agent_replay
    replay.groups = list(cfg.trainer.report.replay_groups)
    control = folder / "control.json"
    if control.exists():
        tuned = json.loads(control.read_text())["groups"].get(str(replay.agent), {}).get("tuning", {}).get("chosen")
        if tuned:
            replay.phase_locking_gain, replay.phase_locking_tau_s = tuned["gain"], tuned["tau_s"]
    return out


def run_replay(cfg: DictConfig, folder: Path) -> dict:
    replay_cfg = replay_config(cfg, folder)
    summary = run_agent_replay(replay_cfg, Run(dir=folder / "agent_replay"))
    rcfg = replay_cfg.trainer.agent_replay
    return {"summary": summary, "policies": [str(p) for p in rcfg.policies], "groups": len(summary["dqn"]["r_groups"]),
            "phase_locking": {"gain": float(rcfg.phase_locking_gain), "tau_s": float(rcfg.phase_locking_tau_s)},
            "participants_react": False}


def replay_tables(results: dict) -> str:
    locking = results["phase_locking"]
    return (replay_table(results["summary"], results["policies"], results["groups"])
            + f"\nPhase locking: K = {locking['gain']:g}, τ = {locking['tau_s']:g} s.\n")
