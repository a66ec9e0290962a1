"""The agent's state from phases, as in Grotta et al. 2024: (arg q, 1 − |q|, ω_a).

    q = mean_{j ≠ a} exp(j(θ_a − θ_j))

arg q > 0: the agent leads the others' mean field; 1 − |q| is 0 when the others are all
at one phase. The phases come from one key (``phase`` true, ``phase_est`` estimated).
"""

from __future__ import annotations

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


def sync_observation(phase: torch.Tensor, omega: torch.Tensor, controlled: int) -> torch.Tensor:
    """The observation [..., 3] = (arg q, 1 − |q|, ω_a)."""
    angle, modulus = sync_state(phase, controlled)
    agent_omega = omega[..., controlled % omega.shape[-1]]
    return torch.stack([angle, 1.0 - modulus, agent_omega.to(angle.dtype)], dim=-1)


class SyncObservation(Transform):
    """Writes ``observation`` [B, 3] from ``phase_key`` [B, M] and ``omega_key`` [B, M].

    Stateless, so on reset it computes the observation of every env of the batch (the
    reset merge of torchrl keeps the old values of the envs that were not reset).
    """

    def __init__(
        self,
        phase_key: str = "phase",
        controlled: int = -1,
        omega_key: str = "omega",
        out_key: str = "observation",
    ):
        super().__init__(in_keys=[phase_key, omega_key], out_keys=[out_key])
        self.phase_key = phase_key
        self.omega_key = omega_key
        self.out_key = out_key
        self.controlled = controlled

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        phase = next_tensordict.get(self.phase_key)
        omega = next_tensordict.get(self.omega_key)
        next_tensordict.set(self.out_key, sync_observation(phase, omega, self.controlled))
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
