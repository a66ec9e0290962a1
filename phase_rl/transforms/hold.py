"""The agent holds its frequency until its observation is measured.

Before the estimator's first phase of an oscillator (a calibration buffer and a window,
l + w samples), ``phase_est`` is a placeholder 0 and the observation built on it says the
group is in phase. A decision on it would change the agent's frequency on nothing, and on a
partly synchronised group those first decisions set the course of the whole trial
(docs/decisions/021-hold-until-observed.md). So, while any oscillator of an env has no estimate yet, the action
applied to that env is ``hold``, the action Δω = 0.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from phase_rl.errors import PhaseRLError


class HoldUntilObserved(Transform):
    """Replaces ``action`` [B] by ``hold`` in the envs whose ``valid_key`` [B, M] is not all True.

    An inverse transform: the policy's choice stays in the rollout, the env applies ``hold``.
    """

    def __init__(self, hold: int, valid_key: str = "phase_est_valid", action_key: str = "action"):
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.hold = int(hold)
        self.valid_key = valid_key

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action_key = self.in_keys_inv[0]
        valid = tensordict.get(self.valid_key, None)
        if valid is None:
            raise PhaseRLError(f"HoldUntilObserved: no {self.valid_key!r} in the step's input (a PhaseEstimator writes it)")
        observed = valid.all(-1)
        action = tensordict.get(action_key)
        return tensordict.set(action_key, torch.where(observed, action, torch.full_like(action, self.hold)))
