"""The ``dqn_eval`` stage: ⟨r⟩ of the trained agents and of the baselines, on the same seeds.

For every group of ``trainer.dqn_eval.groups``: ``trials`` runs of ``duration_s`` (one
batched env, one trial per batch element, seeded with ``seed``), the agent and each
baseline on the same seed, hence the same initial phases and the same frequency noise.
⟨r⟩ of a trial is the time average of r(t) over its samples; reported as mean ± std
(population) over trials. ``rollout`` is the primitive the closed-loop stage reuses.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.data import Categorical
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from phase_rl.device import resolve_device
from phase_rl.factories import make_env, observed_phase_key
from phase_rl.errors import PhaseRLError
from phase_rl.modules.qnet import load_agent, shipped_checkpoint
from phase_rl.run import Run
from phase_rl.signal.circular import order_parameter, set_summary, wrap
from phase_rl.evaluation.controllers import baseline_env_config, baseline_policy

log = logging.getLogger("phase_rl")


def _base(env: EnvBase):
    return getattr(env, "base_env", env)


def rollout(env: EnvBase, policy, duration_s: float, seed: int) -> TensorDictBase:
    """Run ``policy`` (deterministic) for ``duration_s`` from a fresh reset seeded ``seed``.

    Returns the trajectory [B, T] (T = duration_s / dt samples) as ``env.rollout`` gives it:
    the state at each sample at the root, the next one under ``"next"``.
    """
    base = _base(env)
    steps = round(duration_s / base.dt)
    if steps < 1 or steps > base.episode_samples:
        raise PhaseRLError(
            f"trainer.dqn_eval.duration_s: {duration_s} s must be > 0 and <= env.episode_length_s "
            f"({base.episode_samples * base.dt:g} s)"
        )
    if hasattr(policy, "reset"):
        policy.reset()
    env.set_seed(int(seed))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        return env.rollout(steps, policy, tensordict=td, auto_reset=False, break_when_any_done=False)


def time_averaged_r(trajectory: TensorDictBase, others_only: bool = False, controlled: int = -1) -> torch.Tensor:
    """⟨r⟩ per trial [B]: r over all M (or over the others only) averaged over the samples."""
    if not others_only:
        return trajectory["next", "r"][..., 0].mean(-1)
    phase = trajectory["next", "phase"]
    m = phase.shape[-1]
    others = [j for j in range(m) if j != controlled % m]
    return order_parameter(phase[..., others]).mean(-1)


def group_env_config(cfg: DictConfig, group: str) -> DictConfig:
    """The env config of ``group``: ``cfg.env`` if it is that group, else phase_rl/conf/env/<group>.yaml on ``cfg.env``.

    So the settings shared by the groups (σ_ω, dt, actions, integrator, ...) follow
    ``cfg.env`` and its overrides, and the group file brings what is the group's own.
    """
    if group == cfg.env.name:
        return cfg.env
    from phase_rl.config import group_option

    return OmegaConf.merge(cfg.env, group_option("env", group, "trainer.dqn_eval.groups"))


def trial_env_config(cfg: DictConfig, group: str, duration_s: float) -> DictConfig:
    """A resolved copy of ``group``'s env config (:func:`group_env_config`) whose episodes last ``duration_s``."""
    env_cfg = OmegaConf.create(OmegaConf.to_container(group_env_config(cfg, group), resolve=True, enum_to_str=True))
    env_cfg.episode_length_s = float(duration_s)
    return env_cfg


def with_env(cfg: DictConfig, env_cfg: DictConfig) -> DictConfig:
    """A resolved copy of ``cfg`` with ``env_cfg`` as its env."""
    out = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True, enum_to_str=True))
    out.env = OmegaConf.create(OmegaConf.to_container(env_cfg, resolve=True, enum_to_str=True))
    return out


def checkpoint_for(cfg: DictConfig, run: Run, group: str) -> Path:
    """This run's freshly trained agent, else ``trainer.dqn_eval.checkpoints[group]``, else the shipped one."""
    trained = run.artifacts.get("dqn_checkpoints", {})
    if group in trained:
        return Path(trained[group])
    configured = cfg.trainer.dqn_eval.checkpoints
    if group in configured and configured[group]:
        return Path(configured[group])
    return shipped_checkpoint(group)


def evaluate_agents(cfg: DictConfig, run: Run) -> dict:
    """The ``dqn_eval`` stage: every group's agent and the baselines on the same seeds (results.json, figure)."""
    ecfg = cfg.trainer.dqn_eval
    device = resolve_device(cfg.device)
    results: dict = {}
    curves: dict = {}
    phase_key = "phase"
    for group in ecfg.groups:
        env_cfg = trial_env_config(cfg, group, ecfg.duration_s)
        path = checkpoint_for(cfg, run, group)
        actor = load_agent(path, actions=env_cfg.actions, spec=Categorical(len(env_cfg.actions), device=device))
        actor = actor.to(device)  # checkpoints hold CPU weights
        group_results = {"checkpoint": str(path), "baselines": {}}
        curves[group] = {}
        for name in ["dqn", *ecfg.baselines]:
            variant = env_cfg if name == "dqn" else baseline_env_config(env_cfg, name)
            env = make_env(with_env(cfg, variant), batch_size=[ecfg.trials], device=device, seed=ecfg.seed)
            phase_key = observed_phase_key(env)
            policy = actor if name == "dqn" else baseline_policy(
                name, variant, phase_key=phase_key, gain=ecfg.phase_locking_gain, tau_s=ecfg.phase_locking_tau_s)
            entry, curves[group][name] = evaluate_policy(env, policy, ecfg, others_only=name == "no_agent")
            if name == "dqn":
                group_results["dqn"] = entry
            else:
                group_results["baselines"][name] = entry
            log.info("dqn_eval %s %s: <r> = %.4f ± %.4f", group, name, entry["r_mean"], entry["r_std"])
        results[group] = group_results
    run.record({"groups": results, "dqn_eval": {"trials": ecfg.trials, "duration_s": ecfg.duration_s,
                                                "seed": ecfg.seed, "phase_key": phase_key}})
    if ecfg.figure:
        _figure(curves, run.path("dqn_eval.png"), dt=float(cfg.env.dt))
    return results


def evaluate_policy(env, policy, ecfg: DictConfig, others_only: bool) -> tuple[dict, dict]:
    """⟨r⟩ of ``policy`` over the trials of ``env`` (its results entry) and the curves of trial 0."""
    base = env.base_env
    trajectory = rollout(env, policy, ecfg.duration_s, ecfg.seed)
    per_trial = time_averaged_r(trajectory, others_only=others_only, controlled=base.controlled).cpu()
    summary = set_summary(per_trial)
    entry = {"r_mean": summary["mean"], "r_std": summary["std"], "r_trials": per_trial.tolist()}
    phase = trajectory["next", "phase"]
    r_t = order_parameter(phase[..., base.others]) if others_only else trajectory["next", "r"][..., 0]
    a = base.controlled
    rate = wrap(phase[..., a] - trajectory["phase"][..., a]) / base.dt  # dθ_a/dt, coupling included
    curve = {"r": r_t[0].cpu().numpy(), "omega_a": None if others_only else rate[0].cpu().numpy()}
    return entry, curve


def _figure(curves: dict, path: Path, dt: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(curves)
    colors = {"dqn": "C0", "no_agent": "C7", "fixed": "C2", "kuramoto": "C3", "phase_locking": "C4"}
    fig, axes = plt.subplots(2, len(groups), figsize=(6 * len(groups), 6), squeeze=False, sharex=True)
    for col, group in enumerate(groups):
        for name, curve in curves[group].items():
            t = [dt * (i + 1) for i in range(len(curve["r"]))]
            style = {"lw": 1.4 if name == "dqn" else 0.9, "zorder": 3 if name == "dqn" else 2,
                     "color": colors.get(name)}
            axes[0, col].plot(t, curve["r"], label=name, **style)
            if curve["omega_a"] is not None:
                axes[1, col].plot(t, curve["omega_a"], label=name, **style)
        axes[0, col].set_title(f"{group} (trial 0)")
        axes[0, col].set_ylabel("r(t)")
        axes[0, col].set_ylim(0, 1.02)
        axes[1, col].set_ylabel("agent dθ_a/dt [rad/s]")
        axes[1, col].set_xlabel("t [s]")
        axes[0, col].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
