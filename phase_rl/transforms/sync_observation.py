"""The agent's state from phases, as in Grotta et al. 2024: (arg q, 1 − |q|, ω_a).

    q = mean_{j ≠ a} exp(j(θ_a − θ_j))

arg q > 0: the agent leads the others' mean field; 1 − |q| is 0 when the others are all
at one phase. The phases come from one key (``phase`` true, ``phase_est`` estimated); the
agent's own θ_a may come from another (``agent_phase_key="phase"``: a virtual agent knows its
own phase, and only the others' are estimated; docs/decisions/036-known-agent-phase.md).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform


def sync_state(phase: torch.Tensor, controlled: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(arg q, |q|) for phases [..., M], q = mean over j ≠ controlled of exp(j(θ_a − θ_j))."""
    m = phase.shape[-1]
    a = controlled % m
    others = torch.cat([phase[..., :a], phase[..., a + 1 :]], dim=-1)
    mean_cos, mean_sin = torch.cos(others).mean(-1), torch.sin(others).mean(-1)
    cos_a, sin_a = torch.cos(phase[..., a]), torch.sin(phase[..., a])
    # exp(jθ_a) · conj(mean_j exp(jθ_j))
    real = cos_a * mean_cos + sin_a * mean_sin
    imag = sin_a * mean_cos - cos_a * mean_sin
    return torch.atan2(imag, real), torch.sqrt(mean_cos**2 + mean_sin**2)


def sync_observation(phase: torch.Tensor, omega: torch.Tensor, controlled: int,
                     agent_phase: torch.Tensor | None = None) -> torch.Tensor:
    """The observation [..., 3] = (arg q, 1 − |q|, ω_a); θ_a from ``agent_phase [..., M]`` if given."""
    if agent_phase is not None:
        a = controlled % phase.shape[-1]
        phase = torch.cat([phase[..., :a], agent_phase[..., a : a + 1].to(phase.dtype), phase[..., a + 1 :]], -1)
    angle, modulus = sync_state(phase, controlled)
    agent_omega = omega[..., controlled % omega.shape[-1]]
    return torch.stack([angle, 1.0 - modulus, agent_omega.to(angle.dtype)], dim=-1)


def sync_state_numpy(phase: np.ndarray, controlled: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sync_state` for numpy arrays (the live agent's per-sample path; ``sum / (M - 1)`` is
    the mean, without ``ndarray.mean``'s overhead)."""
    m = phase.shape[-1]
    a = controlled % m
    others = np.concatenate([phase[..., :a], phase[..., a + 1 :]], -1)
    mean_cos, mean_sin = np.cos(others).sum(-1) / (m - 1), np.sin(others).sum(-1) / (m - 1)
    cos_a, sin_a = np.cos(phase[..., a]), np.sin(phase[..., a])
    real = cos_a * mean_cos + sin_a * mean_sin
    imag = sin_a * mean_cos - cos_a * mean_sin
    return np.arctan2(imag, real), np.sqrt(mean_cos**2 + mean_sin**2)


def sync_observation_numpy(phase: np.ndarray, omega: np.ndarray, controlled: int) -> np.ndarray:
    """:func:`sync_observation` for numpy arrays, the agent's phase in ``phase`` (the live
    agent's per-sample path)."""
    angle, modulus = sync_state_numpy(phase, controlled)
    agent_omega = omega[..., controlled % omega.shape[-1]]
    return np.stack([angle, 1.0 - modulus, agent_omega.astype(angle.dtype)], -1)


class SyncObservation(Transform):
    """Writes ``observation`` [B, 3] from ``phase_key`` [B, M] and ``omega_key`` [B, M]
    (and the agent's own phase from ``agent_phase_key`` [B, M], if given).

    Stateless, so on reset it computes the observation of every env of the batch (the
    reset merge of torchrl keeps the old values of the envs that were not reset).
    """

    def __init__(
        self,
        phase_key: str = "phase",
        controlled: int = -1,
        omega_key: str = "omega",
        out_key: str = "observation",
        agent_phase_key: str | None = None,
    ):
        in_keys = [phase_key, omega_key] + ([agent_phase_key] if agent_phase_key else [])
        super().__init__(in_keys=in_keys, out_keys=[out_key])
        self.phase_key = phase_key
        self.agent_phase_key = agent_phase_key
        self.omega_key = omega_key
        self.out_key = out_key
        self.controlled = controlled

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        phase = next_tensordict.get(self.phase_key)
        omega = next_tensordict.get(self.omega_key)
        agent_phase = next_tensordict.get(self.agent_phase_key) if self.agent_phase_key else None
        next_tensordict.set(self.out_key, sync_observation(phase, omega, self.controlled, agent_phase))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        phase_spec = observation_spec[self.phase_key]
        observation_spec[self.out_key] = Unbounded(
            shape=(*observation_spec.shape, 3), dtype=phase_spec.dtype, device=phase_spec.device
        )
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)
