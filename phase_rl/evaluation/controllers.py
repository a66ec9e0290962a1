"""Baseline controllers of the agent oscillator, as policies over the env's action set.

They act through the same actuator as the DQN (Δω ∈ ``actions`` on decision samples), so
every comparison is on equal terms. ``baseline_env_config`` gives the env variant each
baseline runs in (``no_agent``: the agent removed from the graph; ``kuramoto``: the agent
coupled like the others).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from phase_rl.envs.kuramoto import build_adjacency, zero_action_index
from phase_rl.errors import PhaseRLError
from phase_rl.signal.circular import wrap, wrap_numpy
from phase_rl.transforms.sync_observation import sync_state, sync_state_numpy

BASELINES = ("no_agent", "fixed", "kuramoto", "phase_locking")


class ConstantAction(TensorDictModuleBase):
    """Always the same action index (the Δω = 0 one: the agent keeps its frequency)."""

    def __init__(self, index: int):
        super().__init__()
        self.in_keys = []
        self.out_keys = ["action"]
        self.index = int(index)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = torch.full(tensordict.batch_size, self.index, dtype=torch.int64, device=tensordict.device)
        tensordict.set("action", action)
        return tensordict


class PhaseLockingController(TensorDictModuleBase):
    """Proportional phase locking onto the others' mean field, quantised to the action set.

    ω_a* = Ω̂ − K · arg q, with Ω̂ the others' mean-field frequency estimated from phases
    alone (first-order low-pass, time constant ``tau_s``, of the sample-to-sample increments
    of ψ = arg mean_j exp(jθ_j)), and arg q the agent's lead over that mean field. On each
    decision it takes the action Δω closest to ω_a* − ω_a. It reads ``phase_key``, so it
    runs on true or estimated phases alike. Its Ω̂ restarts where ``sample`` is 0.

    :meth:`act` is the same rule for one group of numpy phases, without a TensorDict (the live
    agent calls it on every sample); it keeps its own Ω̂, apart from ``forward``'s.
    """

    def __init__(self, actions: Sequence[float], controlled: int, dt: float, *, gain: float = 2.0,
                 tau_s: float = 0.5, phase_key: str = "phase"):
        super().__init__()
        self.in_keys = [phase_key, "omega", "sample"]
        self.out_keys = ["action"]
        self.phase_key = phase_key
        self.register_buffer("actions", torch.tensor([float(a) for a in actions]))
        self._action_values = self.actions.double().numpy()  # act's: forward's cast of the float32 buffer
        self.controlled = int(controlled)
        self.dt = float(dt)
        self.gain = float(gain)
        self.alpha = min(1.0, self.dt / float(tau_s))
        self._psi: torch.Tensor | None = None
        self._omega_hat: torch.Tensor | None = None
        self._group: tuple[float, float] | None = None  # act's (ψ, Ω̂)

    def reset(self) -> None:
        self._psi = None
        self._omega_hat = None
        self._group = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        phase = tensordict.get(self.phase_key)
        m = phase.shape[-1]
        a = self.controlled % m
        omega_a = tensordict.get("omega")[..., a]
        others = torch.cat([phase[..., :a], phase[..., a + 1 :]], dim=-1)
        psi = torch.atan2(torch.sin(others).mean(-1), torch.cos(others).mean(-1))
        fresh = tensordict.get("sample")[..., 0] == 0
        if self._psi is None or self._psi.shape != psi.shape:
            self._psi, self._omega_hat = psi, omega_a.clone()
        else:
            rate = wrap(psi - self._psi) / self.dt
            omega_hat = self._omega_hat + self.alpha * (rate - self._omega_hat)
            self._omega_hat = torch.where(fresh, omega_a, omega_hat)
            self._psi = psi
        lead, _ = sync_state(phase, a)
        target = self._omega_hat - self.gain * lead
        delta = (target - omega_a).unsqueeze(-1)
        actions = self.actions.to(delta.device, delta.dtype)
        tensordict.set("action", (actions - delta).abs().argmin(-1))
        return tensordict

    def act(self, phase: np.ndarray, omega_a: float, restart: bool) -> int:
        """The action index of ``forward`` for one group: phases ``[M]`` (float64), the agent's
        ω_a, and whether Ω̂ restarts (``sample`` 0)."""
        a = self.controlled % len(phase)
        others = np.concatenate([phase[:a], phase[a + 1 :]])
        psi = float(np.arctan2(np.sin(others).sum() / len(others), np.cos(others).sum() / len(others)))
        if self._group is None:
            omega_hat = omega_a
        else:
            previous_psi, previous_hat = self._group
            rate = wrap_numpy(psi - previous_psi) / self.dt
            omega_hat = omega_a if restart else previous_hat + self.alpha * (rate - previous_hat)
        self._group = (psi, omega_hat)
        lead = float(sync_state_numpy(phase, a)[0])
        delta = omega_hat - self.gain * lead - omega_a
        return int(np.abs(self._action_values - delta).argmin())


def baseline_env_config(env_cfg: DictConfig, baseline: str) -> DictConfig:
    """The env config a baseline runs in (a copy of ``env_cfg``)."""
    cfg = OmegaConf.create(OmegaConf.to_container(env_cfg, resolve=True, enum_to_str=True))
    if baseline == "no_agent":
        m = len(cfg.natural_frequencies) + 1
        a = build_adjacency(cfg.adjacency, m)
        c = int(cfg.controlled) % m
        a[c, :] = 0.0
        a[:, c] = 0.0
        cfg.adjacency = a.tolist()
    elif baseline == "kuramoto":
        cfg.agent_coupled = True
        cfg.agent_initial_frequency = None  # the group's mean natural frequency
    elif baseline == "fixed":
        cfg.agent_initial_frequency = None
    elif baseline == "phase_locking":
        pass
    else:
        raise PhaseRLError(f"trainer.dqn_eval.baselines: unknown baseline {baseline!r}; known: {', '.join(BASELINES)}")
    return cfg


def baseline_policy(baseline: str, env_cfg: DictConfig, *, phase_key: str = "phase", gain: float = 2.0,
                    tau_s: float = 0.5) -> TensorDictModuleBase:
    if baseline in ("no_agent", "fixed", "kuramoto"):
        return ConstantAction(zero_action_index(env_cfg.actions))
    if baseline == "phase_locking":
        return PhaseLockingController(env_cfg.actions, env_cfg.controlled, env_cfg.dt, gain=gain, tau_s=tau_s,
                                      phase_key=phase_key)
    raise PhaseRLError(f"trainer.dqn_eval.baselines: unknown baseline {baseline!r}; known: {', '.join(BASELINES)}")
