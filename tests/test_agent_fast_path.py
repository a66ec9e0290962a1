"""The live agent's per-sample path on numpy and floats: each numpy twin gives its torch function's
values, the phase locking's ``act`` gives its TensorDict ``forward``'s actions, and the controller
and the loop's rows equal the same computation done with the torch functions."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from phase_rl.data.recordings import list_markers, read_recording
from phase_rl.evaluation.agent_loop import (
    AgentController,
    AgentLoop,
    AgentSettings,
    TrainedAgent,
)
from phase_rl.evaluation.controllers import PhaseLockingController
from phase_rl.modules.qnet import (
    greedy_numpy,
    load_agent,
    make_qvalue_actor,
    shipped_checkpoint,
)
from phase_rl.serving.inputs import PhaseStream, channel_layout
from phase_rl.serving.online import OnlinePhaseEstimator
from phase_rl.signal.circular import (
    order_parameter,
    order_parameter_numpy,
    wrap,
    wrap_numpy,
)
from phase_rl.signal.motion import ellipse_from_phase, ellipse_from_phase_numpy
from phase_rl.transforms.sync_observation import (
    sync_observation,
    sync_observation_numpy,
    sync_state,
    sync_state_numpy,
)

GROUP = Path(__file__).resolve().parent / "data" / "coupled_group_7.csv"


@pytest.fixture(scope="module")
def trained():
    return TrainedAgent.load()


def drifting_group(samples: int, n: int, seed: int = 0) -> np.ndarray:
    """Phases ``[T, n]`` at 100 Hz of a group whose frequencies (3.5-4.5 rad/s) and spread (0.3 rad)
    make the policies act in both directions."""
    rng = np.random.default_rng(seed)
    t = np.arange(samples)[:, None] / 100.0
    return np.asarray(wrap(torch.as_tensor(rng.uniform(3.5, 4.5, n) * t + rng.normal(0, 0.3, n)
                                           + 0.5 * np.sin(0.7 * t + rng.uniform(0, 6, n)))))


def test_the_numpy_twins_give_the_torch_functions_values():
    rng = np.random.default_rng(1)
    phases = np.concatenate([rng.normal(0, 20, (50, 8)), np.array([[-math.pi, math.pi, 3 * math.pi, -3 * math.pi,
                                                                    0.0, -0.0, 2 * math.pi, 1e-17]])])
    np.testing.assert_array_equal(wrap_numpy(phases), wrap(torch.from_numpy(phases)).numpy())
    for value in phases.ravel()[::7]:
        assert wrap_numpy(float(value)) == float(wrap(torch.tensor(float(value), dtype=torch.float64)))
        assert isinstance(wrap_numpy(float(value)), float)
    assert wrap_numpy(-math.pi) == math.pi and (wrap_numpy(phases) > -math.pi).all()
    torch_phases = torch.from_numpy(phases)
    np.testing.assert_allclose(order_parameter_numpy(phases), order_parameter(torch_phases).numpy(), rtol=0, atol=1e-14)
    alpha, beta = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(ellipse_from_phase_numpy(phases, alpha, beta),
                               ellipse_from_phase(torch_phases, torch.from_numpy(alpha), torch.from_numpy(beta)).numpy(),
                               rtol=0, atol=1e-14)
    assert ellipse_from_phase_numpy(0.5, alpha, beta).shape == (3,)
    omega = rng.normal(4.0, 1.0, phases.shape)
    for controlled in (-1, 2):
        for got, want in zip(sync_state_numpy(phases, controlled), sync_state(torch_phases, controlled)):
            np.testing.assert_allclose(got, want.numpy(), rtol=0, atol=1e-12)
        want = sync_observation(torch_phases, torch.from_numpy(omega), controlled)
        np.testing.assert_allclose(sync_observation_numpy(phases, omega, controlled), want.numpy(), rtol=0, atol=1e-12)


def test_phase_locking_act_gives_the_tensordict_forwards_actions():
    """Over a drifting group with restarts, ``act`` (one group, floats) and ``forward`` (a
    TensorDict of batch 1, as the report runs it) choose the same action at every sample."""
    actions = [-0.4, -0.2, -0.1, 0.0, 0.1, 0.2, 0.4]
    phases = drifting_group(400, 6, seed=3)
    omega = 4.0 + 0.5 * np.sin(np.arange(400) / 40.0)
    restart = np.arange(400) % 150 == 0
    by_forward, by_act = (PhaseLockingController(actions, -1, 0.01, gain=3.0, tau_s=0.3) for _ in range(2))
    chosen = []
    for phase, w, fresh in zip(phases, omega, restart):
        td = TensorDict({"phase": torch.from_numpy(phase)[None], "omega": torch.full((1, 6), w, dtype=torch.float64),
                         "sample": torch.tensor([[0 if fresh else 1]])}, batch_size=[1])
        want = int(by_forward(td)["action"][0])
        assert by_act.act(phase, float(w), restart=bool(fresh)) == want
        chosen.append(want)
    assert len(set(chosen)) >= 3  # the rule moved through the action set
    by_act.reset()
    assert by_act._group is None


@pytest.mark.parametrize("group", ["group1", "group2"])
def test_the_numpy_greedy_action_is_the_qvalue_actors(group):
    """On observations over the whole range the agent meets, the numpy forward picks the action the
    TorchRL QValueActor picks (its Q-values to float32 rounding)."""
    actor = load_agent(shipped_checkpoint(group))
    greedy = greedy_numpy(actor.module[0].module)
    rng = np.random.default_rng(2)
    observations = np.stack([rng.uniform(-math.pi, math.pi, 4000), rng.uniform(0, 1, 4000), rng.uniform(0, 8, 4000)], 1)
    with torch.no_grad():
        td = actor(TensorDict({"observation": torch.as_tensor(observations, dtype=torch.float32)}, batch_size=[4000]))
    values = td["action_value"].numpy()
    top2 = np.sort(values, -1)[:, -2:]
    clear = top2[:, 1] - top2[:, 0] > 1e-5  # not a near-tie, where rounding may pick either
    got = np.array([greedy(o) for o in observations])
    want = td["action"].numpy() if td["action"].ndim == 1 else td["action"].numpy().argmax(-1)
    assert clear.mean() > 0.99 and len(set(got)) >= 3
    np.testing.assert_array_equal(got[clear], want[clear])


def test_the_numpy_greedy_action_refuses_other_layers():
    actor = make_qvalue_actor(11)
    actor.module[0].module[1] = torch.nn.Tanh()
    with pytest.raises(ValueError, match="Tanh"):
        greedy_numpy(actor.module[0].module)


class TorchFormulation(AgentController):
    """The controller's per-sample maths with the torch functions (the formulation of commit
    30925fe, the float64 one): a TensorDict for the phase locking, torch order parameter, wrap and
    sync observation, the QValueActor's network in torch."""

    def __init__(self, trained, participants, settings):
        super().__init__(trained, participants, settings)
        self._qnet = load_agent(trained.path, actions=self.env.action_values).module[0].module if settings.policy == "dqn" else None

    def step(self, phases, measured):
        following = self._presence(np.asarray(phases, dtype=np.float64), np.asarray(measured, dtype=bool))
        present = torch.as_tensor(np.asarray(phases, dtype=np.float64)[self.present])
        group = torch.cat([present, torch.tensor([self.phase], dtype=torch.float64)])
        if following:
            self._decide_torch(group)
        r = float(order_parameter(group)) if len(present) else math.nan
        r_without = float(order_parameter(present)) if len(present) else math.nan
        out = (self.phase, self.omega, r, r_without, int(np.count_nonzero(measured)), not following)
        self._advance_torch(np.asarray(phases, dtype=np.float64))
        self.sample += 1
        self._locked_for += 1
        return out

    def _decide_torch(self, phases):
        decision = self.sample % self.env.samples_per_decision == 0
        index = None
        if self._locking is not None:
            td = TensorDict({"phase": phases[None], "omega": torch.full_like(phases, self.omega)[None],
                             "sample": torch.tensor([[self._locked_for]])}, batch_size=[1])
            index = int(self._locking(td)["action"][0])
        elif self._qnet is not None and decision:
            with torch.no_grad():
                index = int(self._qnet(sync_observation(phases, torch.full_like(phases, self.omega), -1).float()).argmax(-1))
        if decision and index is not None:
            actions = torch.tensor(self.env.action_values, dtype=torch.float64)
            self.omega = float((self.omega + actions[index]).clamp(self.env.omega_min, self.env.omega_max))
            self.decisions += 1

    def _advance_torch(self, phases):
        if not self.env.agent_coupled:
            self.phase = float(wrap(torch.tensor(self.phase + self.env.dt * self.omega, dtype=torch.float64)))
            return
        others = np.where(self.present, phases, self.phase)
        phase = torch.as_tensor(np.insert(others, self.env.controlled, self.phase))
        omega = torch.zeros_like(phase)
        omega[self.env.controlled] = self.omega
        self.phase = float(wrap(self.env.integrate(phase[None], omega[None])[0, self.env.controlled]))


@pytest.mark.parametrize("policy", ["dqn", "phase_locking", "kuramoto", "fixed"])
def test_the_controller_equals_its_torch_formulation(trained, policy):
    """Every output of a 4 s replay with a warm-up, a late participant and a lost one: the numpy
    path against the torch one, to 1e-9 (the agent's phase integrates, so a drift would show)."""
    settings = AgentSettings(policy=policy, default_frequency=3.0, lost_after_s=0.3)
    fast, reference = AgentController(trained, 5, settings), TorchFormulation(trained, 5, settings)
    phases = drifting_group(400, 5)
    phases[:20] = np.nan
    phases[20:40, 1] = np.nan
    measured = np.isfinite(phases)
    measured[150:260, 3] = False  # extrapolated for 1.1 s: lost after 0.3 s, then back
    frequencies = set()
    for sample, (p, m) in enumerate(zip(phases, measured)):
        got, want = fast.step(p, m), reference.step(p, m)
        values = (got.phase, got.frequency, got.r, got.r_without_agent, got.measured, got.default)
        np.testing.assert_allclose(values, want, rtol=0, atol=1e-9, equal_nan=True, err_msg=f"sample {sample}")
        frequencies.add(got.frequency)
    assert fast.decisions == reference.decisions
    if policy in ("dqn", "phase_locking"):
        assert len(frequencies) >= 3  # the policy acted


def test_the_loop_rows_are_the_torch_synthesis_of_the_agents_phase(trained):
    """At 250 Hz input (resampled to 100 Hz: the row's phase is extrapolated by the resampler's
    offset), with the amplitude matched to the group: the row's phase and position are torch's
    wrap and ellipse_from_phase of the controller's last sample."""
    markers = list_markers(GROUP)
    positions = np.stack([read_recording(GROUP, marker=m).positions for m in markers], 1)[:120]  # [T, 7, 3] m
    fine = np.arange(300) / 250.0
    upsampled = np.stack([[np.interp(fine, np.arange(120) / 100.0, positions[:, k, a]) for a in range(3)]
                          for k in range(len(markers))]).transpose(2, 0, 1)
    layout = channel_layout("test", 3 * len(markers), [f"{m}_{a}" for m in markers for a in "XYZ"], ["m"] * 3 * len(markers))
    stream = PhaseStream(OnlinePhaseEstimator.from_checkpoint(calibration_samples=20, backend="torch"), layout)
    loop = AgentLoop(stream, trained, AgentSettings(policy="dqn", amplitude_m=None, centre_m=(0.1, -0.2, 1.0)), 250.0)
    offsets = set()
    for k, position in enumerate(upsampled):
        row = loop.step(position, k / 250.0)
        last, offset = loop.last, loop.resampler.offset_s()
        offsets.add(round(offset, 6))
        phase = wrap(torch.tensor(last.phase + last.frequency * offset, dtype=torch.float64))
        xyz = ellipse_from_phase(phase, torch.tensor([0.1, -0.2, 1.0], dtype=torch.float64), torch.from_numpy(loop.beta))
        want = [k / 250.0, float(phase), last.frequency, *xyz.tolist(), last.r, last.r_without_agent, last.measured]
        np.testing.assert_allclose(row, want, rtol=0, atol=1e-12, equal_nan=True, err_msg=f"input sample {k}")
    assert len(offsets) > 1 and loop.beta[0] != 0.1  # extrapolated rows, and the amplitude was matched
    assert np.isfinite(row[6]) and loop.controller.decisions > 0
