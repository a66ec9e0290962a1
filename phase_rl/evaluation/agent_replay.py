"""The ``agent_replay`` stage: every policy joins recorded groups from their start (docs/agent.md).

Groups: the synthetic protocol's coupled trials of ``trainer.agent_replay.groups`` (with the
run's ``data.synthetic``; ``+experiment=agent_replay`` sets 7 participants, the group size the
shipped agents were trained for), or every recording of the folder ``trainer.agent_replay.source``
(one group per file, one marker per participant).

Each participant's phase is estimated causally (the live estimator's computation, with its
calibration buffer); the phases do not depend on the policy, so they are estimated once per
group and every policy's :class:`AgentController` runs on them sample by sample, as in
``python -m phase_rl.agent``. **The participants of a replay do not react to the agent**: what
is measured is how well the agent follows a group, not how a group and an agent synchronise.

Reported per policy: ⟨r⟩ of the group with the agent (over the samples where the group has an
estimate), the agent's phase error against the group's mean phase (estimated, and true where the
recording has its latent phases), and the DQN's paired differences of ⟨r⟩ against the
fixed-frequency and phase-locking agents with 95 % intervals (paired over the groups).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig

from phase_rl.errors import PhaseRLError
from phase_rl.evaluation.agent_loop import (
    AgentController,
    AgentSettings,
    ModelRateResampler,
    TrainedAgent,
)
from phase_rl.evaluation.closed_loop import paired_difference
from phase_rl.run import Run, atomic_write_text
from phase_rl.serving.online import OnlinePhaseEstimator
from phase_rl.signal.circular import set_summary, wrap

log = logging.getLogger("phase_rl")

#: The baselines the DQN is compared with, pair by pair.
PAIRED_AGAINST = ("fixed", "phase_locking")


@dataclass
class Group:
    """One recorded group: positions ``[T, n, 3]`` (m) at ``rate``; latent phases ``[T, n]`` if known."""

    name: str
    positions: np.ndarray
    rate: float
    names: tuple[str, ...]
    latent: np.ndarray | None = None


def synthetic_groups(data_cfg, groups: list[int]) -> list[Group]:
    """The coupled trials of the synthetic protocol's ``groups``, one :class:`Group` each."""
    from omegaconf import OmegaConf

    from phase_rl.data.config import SyntheticConfig
    from phase_rl.data.synthetic import generate

    cfg = SyntheticConfig(**OmegaConf.to_container(data_cfg.synthetic, resolve=True)) if data_cfg is not None else SyntheticConfig()
    if "coupled" not in cfg.conditions:
        raise PhaseRLError(f"data.synthetic.conditions: {list(cfg.conditions)} has no coupled trials to replay")
    outside = [g for g in groups if not 1 <= g <= cfg.groups]
    if outside:
        raise PhaseRLError(f"trainer.agent_replay.groups: {outside} outside the protocol's groups 1..{cfg.groups}")
    trajectories = [t for t in generate(cfg) if t.condition == "coupled" and t.group in groups]
    out = []
    for g in groups:
        for trial in sorted({t.trial for t in trajectories if t.group == g}):
            members = sorted((t for t in trajectories if t.group == g and t.trial == trial), key=lambda t: t.participant)
            length = min(len(t) for t in members)
            out.append(Group(
                f"g{g}_coupled_t{trial}", np.stack([t.positions[:length] for t in members], 1), members[0].rate,
                tuple(f"P{t.participant}" for t in members), np.stack([t.extra["latent_phase"][:length] for t in members], 1),
            ))  # fmt: skip
    return out


def folder_groups(folder: str) -> list[Group]:
    """Every recording of ``folder`` as a group: all its markers are its participants."""
    from phase_rl.data.recordings import (
        SUPPORTED_SUFFIXES,
        check_scale,
        list_markers,
        read_recording,
    )

    paths = sorted(p for p in Path(folder).expanduser().glob("*") if p.suffix.lower() in SUPPORTED_SUFFIXES)
    if not paths:
        raise PhaseRLError(f"trainer.agent_replay.source={folder}: no recordings ({', '.join(SUPPORTED_SUFFIXES)})")
    out = []
    for path in paths:
        names = list_markers(path)
        if len(names) < 2:
            raise PhaseRLError(f"{path}: {len(names)} markers; a group recording has one marker per participant (>= 2)")
        trajectories = [check_scale(read_recording(path, marker=m)) for m in names]
        out.append(Group(path.stem, np.stack([t.positions for t in trajectories], 1), trajectories[0].rate, tuple(names)))
    return out


def model_rate_group(group: Group, rate: float, duration_s: float | None) -> Group:
    """``group`` at the estimator's ``rate`` (:class:`ModelRateResampler`, as live), cut to ``duration_s``."""
    resampler = ModelRateResampler(group.rate, rate)
    positions = np.stack([s for p in group.positions for s in resampler.push(p)])
    latent = None
    if group.latent is not None:
        source_t, t = np.arange(len(group.latent)) / group.rate, np.arange(len(positions)) / rate
        latent = np.stack([np.interp(t, source_t, column) for column in group.latent.T], 1)
    if duration_s is not None:
        keep = round(duration_s * rate)
        positions, latent = positions[:keep], None if latent is None else latent[:keep]
    return Group(group.name, positions, rate, group.names, latent)


def replay(phases: np.ndarray, measured: np.ndarray, trained: TrainedAgent, settings: AgentSettings) -> dict:
    """One policy joining one group: the agent's phase, frequency, r and r without it, ``[T]`` each."""
    controller = AgentController(trained, phases.shape[1], settings)
    samples = [controller.step(p, m) for p, m in zip(phases, measured)]
    return {
        "phase": np.array([s.phase for s in samples]), "frequency": np.array([s.frequency for s in samples]),
        "r": np.array([s.r for s in samples]), "r_without_agent": np.array([s.r_without_agent for s in samples]),
        "default": np.array([s.default for s in samples]), "decisions": controller.decisions,
    }  # fmt: skip


def mean_phase_error(agent: np.ndarray, phases: np.ndarray, scored: np.ndarray) -> float:
    """Mean |θ_a − ψ| over ``scored`` samples, ψ = arg mean_j exp(jθ_j) of the finite ``phases [T, n]``."""
    finite = np.isfinite(phases)
    z = np.where(finite, np.exp(1j * np.nan_to_num(phases)), 0).sum(1)
    error = wrap(torch.as_tensor(agent - np.angle(z))).abs().numpy()
    return float(error[scored].mean()) if scored.any() else math.nan


def group_frequency(phases: np.ndarray, rate: float) -> float:
    """The group's mean frequency (rad/s): the slope of each participant's unwrapped estimated phase."""
    slopes = []
    for column in phases.T:
        seen = np.flatnonzero(np.isfinite(column))
        if len(seen) > rate:
            unwrapped = np.unwrap(column[seen])
            slopes.append((unwrapped[-1] - unwrapped[0]) / ((seen[-1] - seen[0]) / rate))
    if not slopes:
        raise PhaseRLError("agent_replay: a group has no participant with a phase for more than a second")
    return float(np.mean(slopes))


def estimate_group(group: Group, online: OnlinePhaseEstimator) -> tuple[np.ndarray, np.ndarray]:
    """Each participant's causal phases and measured flags ``[T, n]`` (``OnlinePhaseEstimator.estimate``:
    the streaming step's phases, computed for the whole recording at once)."""
    phases, measured = [], []
    for i in range(group.positions.shape[1]):
        phases.append(online.estimate(group.positions[:, i], rate=group.rate))
        measured.append(np.asarray(online.measured, dtype=bool))
    return np.stack(phases, 1), np.stack(measured, 1)


def evaluate_group(group: Group, online: OnlinePhaseEstimator, trained: TrainedAgent, rcfg: DictConfig) -> dict:
    """Every policy of ``rcfg.policies`` on ``group`` (at the estimator's rate): metrics and traces."""
    phases, measured = estimate_group(group, online)
    frequency = rcfg.default_frequency if rcfg.default_frequency is not None else group_frequency(phases, group.rate)
    entry, traces = {"default_frequency": frequency}, {"participants": phases, "latent": group.latent}
    for policy in rcfg.policies:
        settings = AgentSettings(
            policy=str(policy), default_frequency=frequency, lost_after_s=rcfg.lost_after_s,
            min_participants=rcfg.min_participants, phase_locking_gain=rcfg.phase_locking_gain,
            phase_locking_tau_s=rcfg.phase_locking_tau_s,
        )  # fmt: skip
        out = replay(phases, measured, trained, settings)
        scored = np.isfinite(out["r"])
        entry[str(policy)] = {
            "r_mean": float(out["r"][scored].mean()), "decisions": out["decisions"],
            "phase_error_estimated": mean_phase_error(out["phase"], phases, scored),
            "phase_error_true": mean_phase_error(out["phase"], group.latent, scored) if group.latent is not None else math.nan,
            "default_share": float(out["default"][scored].mean()),
        }  # fmt: skip
        entry["r_without_agent"] = float(out["r_without_agent"][scored].mean())
        traces[str(policy)] = out
    if group.latent is not None:
        from phase_rl.signal.circular import order_parameter

        entry["r_true_without_agent"] = float(order_parameter(torch.as_tensor(group.latent)).mean())
    return entry, traces


def summarise(entries: dict[str, dict], policies: list[str]) -> dict:
    """Mean ± std over the groups per policy, and the DQN's paired differences (dqn − baseline)."""
    summary = {}
    for policy in policies:
        r = torch.tensor([e[policy]["r_mean"] for e in entries.values()], dtype=torch.float64)
        row = {"r": set_summary(r), "r_groups": r.tolist()}
        for key in ("phase_error_estimated", "phase_error_true", "default_share"):
            row[key] = set_summary(torch.tensor([e[policy][key] for e in entries.values()], dtype=torch.float64))
        summary[policy] = row
    without = torch.tensor([e["r_without_agent"] for e in entries.values()], dtype=torch.float64)
    summary["r_without_agent"] = set_summary(without)
    if "dqn" in policies:
        dqn = torch.tensor(summary["dqn"]["r_groups"], dtype=torch.float64)
        summary["paired"] = {
            other: paired_difference(torch.tensor(summary[other]["r_groups"], dtype=torch.float64), dqn)
            for other in PAIRED_AGAINST if other in policies
        }  # fmt: skip
    return summary


def replay_table(summary: dict, policies: list[str], groups: int) -> str:
    """The markdown table of the stage (agent_replay.md)."""
    without = summary["r_without_agent"]
    lines = [
        f"Groups: {groups}; r without the agent {without['mean']:.4f} ± {without['std']:.4f}. The replayed participants do not react to the agent.",
        "",
        "| policy | <r> with agent | phase error vs group mean, estimated (rad) | vs true (rad) | DQN − policy (95 % CI, paired) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for policy in policies:
        row = summary[policy]
        paired = summary.get("paired", {}).get(policy)
        difference = f"{paired['mean']:+.4f} ({paired['low']:+.4f} to {paired['high']:+.4f})" if paired else "—"
        true = row["phase_error_true"]
        true_text = f"{true['mean']:.4f} ± {true['std']:.4f}" if true["n"] else "—"
        lines.append(
            f"| {policy} | {row['r']['mean']:.4f} ± {row['r']['std']:.4f} "
            f"| {row['phase_error_estimated']['mean']:.4f} ± {row['phase_error_estimated']['std']:.4f} | {true_text} | {difference} |"
        )
    return "\n".join(lines) + "\n"


def plot_replay(traces: dict, name: str, rate: float, path: Path) -> None:
    """r(t) of every policy, and the participants' and the DQN agent's phases, on one group."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies = [p for p in traces if p not in ("participants", "latent")]
    t = np.arange(len(traces["participants"])) / rate
    fig, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    for policy in policies:
        axes[0].plot(t, traces[policy]["r"], lw=1.4 if policy == "dqn" else 0.9, label=policy)
    axes[0].plot(t, traces[policies[0]]["r_without_agent"], "k:", lw=0.9, label="without agent")
    axes[0].set(ylabel="r(t)", ylim=(0, 1.02), title=f"{name}: the agent joins the group (replayed: the group does not react)")
    axes[0].legend(fontsize=8, loc="lower right")
    shown = policies[0] if "dqn" not in policies else "dqn"
    for j, column in enumerate(traces["participants"].T):
        axes[1].plot(t, column, ".", ms=1.0, color="0.6", label="participants (estimated)" if j == 0 else None)
    axes[1].plot(t, traces[shown]["phase"], ".", ms=1.5, color="C3", label=f"agent ({shown})")
    axes[1].set(xlabel="t (s)", ylabel="phase (rad)", ylim=(-math.pi, math.pi))
    axes[1].legend(fontsize=8, loc="lower right", markerscale=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_agent_replay(cfg: DictConfig, run: Run) -> dict:
    """The stage: every policy on every group; results.json, agent_replay.md and a figure."""
    rcfg = cfg.trainer.agent_replay
    policies = [str(p) for p in rcfg.policies]
    trained = TrainedAgent.load(rcfg.checkpoint, rcfg.agent)
    online = OnlinePhaseEstimator.from_checkpoint(cfg.transforms.get("checkpoint") or run.artifacts.get("estimator_checkpoint"),
                                                  calibration_samples=rcfg.calibration_samples)
    groups = folder_groups(rcfg.source) if rcfg.source else synthetic_groups(cfg.data, list(rcfg.groups))
    entries, first = {}, None
    for group in groups:
        group = model_rate_group(group, online.rate, rcfg.duration_s)
        entries[group.name], traces = evaluate_group(group, online, trained, rcfg)
        first = first or (group.name, traces)
        log.info("agent_replay %s: %s", group.name, ", ".join(f"{p} <r> {entries[group.name][p]['r_mean']:.4f}" for p in policies))
    summary = summarise(entries, policies)
    run.record({"agent_replay": {
        "groups": entries, "summary": summary, "checkpoint": str(trained.path), "trained_size": trained.trained_size,
        "participants": sorted({len(g.names) for g in groups}), "source": rcfg.source or "synthetic coupled",
        "calibration_samples": rcfg.calibration_samples, "participants_react": False,
    }})  # fmt: skip
    table = replay_table(summary, policies, len(entries))
    atomic_write_text(run.path("agent_replay.md"), table)
    print(table)
    if rcfg.figure and first is not None:
        plot_replay(first[1], first[0], online.rate, run.path("figures", "agent_replay.png"))
    return summary


def write_vicon_group(path: str | Path, group: Group, description: str = "", decimals: int = 1) -> Path:
    """``group`` as a Vicon Nexus trajectory CSV (millimetres, one marker per participant, blank = gap)."""
    lines = [str(group.name), f"Description:,{description}", "", "TRAJECTORIES", f"{group.rate:.6f},Hz",
             "," + ",".join(f"{name},," for name in group.names),
             "Field #," + ",".join("X,Y,Z" for _ in group.names), "," + ",".join("mm,mm,mm" for _ in group.names)]
    millimetres = group.positions * 1000.0
    for frame, row in enumerate(millimetres, 1):
        cells = ["" if not np.isfinite(v) else f"{v:.{decimals}f}" for v in row.reshape(-1)]
        lines.append(f"{frame}," + ",".join(cells))
    atomic_write_text(Path(path), "\n".join(lines) + "\n")
    return Path(path)


def write_sample_group(path: str | Path, group: int = 4, trial: int = 1, participants: int = 7, duration_s: float = 30.0) -> Path:
    """The shipped sample (tests/data/coupled_group_7.csv): one coupled trial of the synthetic
    protocol (its default seed) with ``participants`` participants, cut to ``duration_s``."""
    from omegaconf import OmegaConf

    from phase_rl.data.config import DataConfig

    data = OmegaConf.structured(DataConfig)
    data.synthetic.participants, data.synthetic.conditions, data.synthetic.trials = participants, ["coupled"], trial
    data.synthetic.groups = group
    chosen = next(g for g in synthetic_groups(data, [group]) if g.name.endswith(f"_t{trial}"))
    keep = round(duration_s * chosen.rate)
    how = (f"synthetic protocol (phase_rl.data.synthetic; seed {data.synthetic.seed}) group {group} coupled trial {trial}; "
           f"written by phase_rl.evaluation.agent_replay.write_sample_group (docs/agent.md)")
    return write_vicon_group(path, Group(chosen.name, chosen.positions[:keep], chosen.rate, chosen.names), how)
