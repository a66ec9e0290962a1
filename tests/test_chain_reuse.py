"""The estimation chain appended to an env that is not the Kuramoto env: composing transforms
in a new task, and their state as TorchRL state (``state_dict`` round-trips it)."""

import subprocess
import sys

import pytest
import torch
from helpers import untrained
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, TransformedEnv, check_env_specs

from phase_rl.transforms import CalibrationBuffer, MotionSynthesis, PhaseEstimator

ALPHA, BETA = torch.tensor([0.1, -0.2, 1.0]), torch.tensor([0.12, 0.02, 0.0])


class MetronomeEnv(EnvBase):
    """B metronomes of M beats each, at fixed frequencies: emits ``phase [B, M]``; no agent (the
    action is ignored). A stand-in for any task whose state has oscillator phases."""

    def __init__(self, batch: int = 2, m: int = 3, dt: float = 0.01, seed: int = 0):
        super().__init__(batch_size=torch.Size([batch]))
        self.dt, self.m = dt, m
        self.omega = torch.linspace(3.0, 5.0, m)
        self.observation_spec = Composite(phase=Bounded(-torch.pi, torch.pi, shape=(batch, m)), shape=(batch,))
        self.action_spec = Unbounded(shape=(batch, 1))
        self.reward_spec = Unbounded(shape=(batch, 1))
        self._set_seed(seed)

    def _reset(self, tensordict=None, **kwargs):
        phase = (torch.rand(*self.batch_size, self.m, generator=self.rng) * 2 - 1) * torch.pi
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict({"phase": phase, "done": done, "terminated": done.clone()}, batch_size=self.batch_size)

    def _step(self, tensordict):
        phase = torch.remainder(tensordict["phase"] + self.omega * self.dt + torch.pi, 2 * torch.pi) - torch.pi
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict({"phase": phase, "reward": torch.zeros(*self.batch_size, 1), "done": done,
                           "terminated": done.clone()}, batch_size=self.batch_size)

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(int(seed or 0))


def metronome_chain(seed: int = 7) -> TransformedEnv:
    torch.manual_seed(0)
    return TransformedEnv(MetronomeEnv(), Compose(
        MotionSynthesis(ALPHA, BETA, noise_m=5e-4, seed=seed),
        CalibrationBuffer(samples=20),
        PhaseEstimator(untrained()),
    ))


def test_the_chain_appends_to_another_env_and_passes_the_spec_check():
    env = metronome_chain()
    check_env_specs(env)
    rollout = env.rollout(60)
    valid = rollout["next", "phase_est_valid"]
    assert not valid[:, :25].any() and valid[:, -1].all()  # l + w = 30 samples of warm-up
    assert rollout["next", "calibration_samples"].eq(20).all()


def test_a_state_dict_round_trip_mid_rollout_reproduces_the_rollout_bit_for_bit():
    """Stop after 25 samples (the buffers still filling), save env.state_dict() and the carried
    tensordict, go on for 40; a fresh env of the same chain loaded with that state goes on the same."""
    zero = lambda td: td.set("action", torch.zeros(2, 1))  # noqa: E731
    first = metronome_chain()
    start = first.rollout(25, zero, return_contiguous=True)
    carried = start[:, -1]["next"].clone()
    saved = first.state_dict()
    expected = first.rollout(40, zero, tensordict=carried.clone(), auto_reset=False)

    second = metronome_chain(seed=99)  # other noise: only the loaded state can make it agree
    second.reset()
    second.load_state_dict(saved)
    replayed = second.rollout(40, zero, tensordict=carried.clone(), auto_reset=False)
    for key in ("position", "position_cal", "phase_est", "phase_est_valid"):
        assert torch.equal(replayed["next", key], expected["next", key]), key


@pytest.mark.slow
def test_importing_the_transforms_loads_no_env_data_or_cli_module():
    code = ("import sys; from phase_rl.transforms import CalibrationBuffer, MotionSynthesis, PhaseEstimator; "
            "print(' '.join(m for m in sys.modules if m.startswith('phase_rl')))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert "phase_rl.transforms.estimation" in loaded
    forbidden = [m for m in loaded if m.startswith(("phase_rl.envs", "phase_rl.data", "phase_rl.factories"))
                 or m in ("phase_rl.train", "phase_rl.estimate", "phase_rl.stream", "phase_rl.export", "phase_rl.report")]
    assert forbidden == []
