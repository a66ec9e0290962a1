"""Gaussian noise on the phases the agent sees: training an agent for the errors of an estimator.

An agent trained on the exact phases of the simulation meets, in the closed loop, phases
estimated with errors of a few hundredths of a radian; ``PhaseNoise`` adds N(0, σ) per
oscillator and sample to ``in_key`` and writes ``out_key``, which SyncObservation then reads
(``trainer.dqn.phase_noise``; docs/decisions/039-phase-noise-training.md).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs.transforms import Transform

from phase_rl.signal.circular import wrap
from phase_rl.transforms.seeding import generator_on, restored_generator, saved_generator


class PhaseNoise(Transform):
    """``out_key [B, M]`` = ``in_key [B, M]`` + N(0, ``sigma``) rad (wrapped), drawn from a generator seeded ``seed``.

    ``phase_rl.factories.build_chain`` seeds it with ``noise_seed(env seed, "phase_noise")``, a stream
    independent of the env's own draws. Memoryless: a reset draws a new noise sample for the
    reset envs' first observation and keeps nothing else.
    """

    def __init__(self, sigma: float, seed: int = 0, in_key: str = "phase", out_key: str = "phase_noisy"):
        if sigma < 0:
            raise ValueError(f"PhaseNoise: sigma must be >= 0 rad, got {sigma!r}")
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.sigma = float(sigma)
        self.seed = int(seed)
        self.generator = torch.Generator().manual_seed(self.seed)

    def _apply_transform(self, phase: torch.Tensor) -> torch.Tensor:
        self.generator = generator_on(self.generator, self.seed, phase.device)
        noise = torch.randn(phase.shape, generator=self.generator, device=phase.device, dtype=phase.dtype)
        return wrap(phase + self.sigma * noise)  # in (-π, π], as the env's

    def get_extra_state(self) -> dict:
        return {"generator": saved_generator(self.generator)}

    def set_extra_state(self, state: dict) -> None:
        self.generator = restored_generator(state["generator"])

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec[self.out_keys[0]] = observation_spec[self.in_keys[0]].clone()
        return observation_spec
