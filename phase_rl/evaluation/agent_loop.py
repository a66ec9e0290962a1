"""The virtual agent in a group of people: the participants' estimated phases in, the agent's
oscillator, frequency and 3-D position out, one sample at a time.

:class:`AgentController` is the agent's side: its oscillator is integrated with the Kuramoto env
it was trained in (``KuramotoEnv.integrate`` at ``env.dt``), every ``env.control_period`` its
policy reads the sync observation of the group *with* the agent (``sync_observation``, the
DQN's input, whatever the group size) and changes its frequency by one of ``env.actions``,
clamped to ``[env.omega_min, env.omega_max]``, as in training. The env's settings come from the
DQN checkpoint, never from constants here. The baseline policies are those of
``phase_rl.evaluation.controllers``.

:class:`AgentLoop` puts it behind the live estimator: positions of the participants (any rate at
or above the estimator's, resampled online to it) -> :class:`PhaseStream` (the
``OnlinePhaseEstimator`` step of ``python -m phase_rl.stream``) -> the controller -> one output
row per input sample (:data:`COLUMNS`). ``python -m phase_rl.agent`` and the ``agent_replay``
stage run it (docs/agent.md).

Safe behaviour: until every participant has a phase, and while fewer than ``min_participants``
are present (a participant extrapolated through a gap longer than ``lost_after_s`` is absent:
out of r and of the observation), the agent moves at its default frequency and takes no
decision; every change is reported through ``warn``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from phase_rl.envs.kuramoto import KuramotoEnv
from phase_rl.errors import PhaseRLError
from phase_rl.evaluation.controllers import PhaseLockingController
from phase_rl.modules.qnet import (
    greedy_numpy,
    load_agent,
    read_checkpoint,
    shipped_checkpoint,
)
from phase_rl.serving.inputs import RATE_TOLERANCE, PhaseStream
from phase_rl.signal.circular import order_parameter_numpy, wrap_numpy
from phase_rl.signal.motion import ellipse_from_phase_numpy, reference_parameters
from phase_rl.transforms.sync_observation import sync_observation_numpy

#: The output columns, in this order (docs/agent.md).
COLUMNS = ("t", "agent_phase", "agent_frequency", "agent_x", "agent_y", "agent_z", "r", "r_without_agent", "measured")
POLICIES = ("dqn", "fixed", "kuramoto", "phase_locking")
#: Half peak-to-peak (m) of the agent's motion while a matched amplitude is not known yet.
FALLBACK_AMPLITUDE_M = 0.1


@dataclass(frozen=True)
class AgentSettings:
    """How the agent behaves (the ``python -m phase_rl.agent`` keys of the same names)."""

    policy: str = "dqn"
    default_frequency: float | None = None  # rad/s; None: the trained env's initial frequency
    lost_after_s: float = 1.0  # a participant extrapolated for longer leaves r and the observation
    min_participants: int = 2  # fewer present: the group is lost, the agent goes back to the default
    phase_locking_gain: float = 2.0
    phase_locking_tau_s: float = 0.5
    amplitude_m: float | None = FALLBACK_AMPLITUDE_M  # None: the participants' mean (paper's synthesis)
    centre_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class TrainedAgent:
    """A DQN checkpoint: its path and the config of the env it was trained in."""

    path: Path
    env_config: dict

    @classmethod
    def load(cls, checkpoint: str | Path | None = None, group: str = "group1") -> TrainedAgent:
        """``checkpoint`` (None: the shipped agent of ``group``); one-line CheckpointError if it
        is not a DQN checkpoint (an estimator's, a foreign file)."""
        path = Path(checkpoint) if checkpoint is not None else shipped_checkpoint(group)
        if checkpoint is None and not path.is_file():
            raise PhaseRLError(f"agent={group}: no shipped agent of that name (group1, group2)")
        config = dict(read_checkpoint(path)["env_config"])
        for key in ("dt", "control_period", "actions", "omega_min", "omega_max"):
            if key not in config:
                raise PhaseRLError(f"{path}: its env config lacks {key!r}; not an agent of the Kuramoto env")
        return cls(path, config)

    @property
    def trained_size(self) -> int:
        """M of training: the env's oscillators, the agent included."""
        return len(self.env_config["natural_frequencies"]) + 1

    @property
    def initial_frequency(self) -> float:
        """The agent's initial frequency in training (rad/s): the env's, or its group's mean."""
        given = self.env_config.get("agent_initial_frequency")
        natural = self.env_config["natural_frequencies"]
        return float(given) if given is not None else float(sum(natural) / len(natural))


def agent_env(trained: TrainedAgent, participants: int, frequency: float, coupled: bool) -> KuramotoEnv:
    """The trained env's dynamics for ``participants`` + the agent (placeholder frequencies: only
    the agent's row is integrated); ``coupled``: the agent feels the participants (kuramoto)."""
    config = {k: v for k, v in trained.env_config.items() if k != "_target_"}
    config.update(natural_frequencies=[frequency] * participants, agent_initial_frequency=frequency,
                  agent_coupled=coupled or bool(config.get("agent_coupled", False)))
    return KuramotoEnv(**config, dtype=torch.float64)


@dataclass
class AgentSample:
    """The agent at one sample of the estimator's rate."""

    phase: float  # θ_a before this sample's integration (rad, wrapped)
    frequency: float  # ω_a from this sample on (rad/s)
    r: float  # order parameter of the present participants and the agent (NaN: none present)
    r_without_agent: float
    measured: int  # participants measured (not extrapolated) at this sample
    default: bool  # the agent moves at its default frequency (not every participant seen yet, or group lost)


class AgentController:
    """The agent's oscillator and policy, fed the participants' phases sample by sample.

    ``step(phases [n], measured [n])`` at the estimator's rate, which must be the trained env's
    1 / dt. ``warn(sample, message)`` is told when participants leave or come back and when the
    agent falls back to, or leaves, its default frequency. Per sample it works on numpy arrays and
    floats (the Q-network too: :func:`greedy_numpy`); torch runs only the coupled agent's integrator.
    """

    def __init__(self, trained: TrainedAgent, participants: int, settings: AgentSettings,
                 warn: Callable[[int, str], None] | None = None, names: Sequence[str] | None = None):
        if settings.policy not in POLICIES:
            raise PhaseRLError(f"policy={settings.policy}: not one of {', '.join(POLICIES)}")
        if participants < 1:
            raise PhaseRLError("the agent needs at least one participant")
        self.trained, self.settings, self.n = trained, settings, int(participants)
        self.names = list(names) if names is not None else [str(i + 1) for i in range(self.n)]
        self.warn = warn or (lambda sample, message: None)
        frequency = settings.default_frequency if settings.default_frequency is not None else trained.initial_frequency
        self.env = agent_env(trained, self.n, frequency, coupled=settings.policy == "kuramoto")
        self.default_frequency = float(frequency)
        self.lost_after = max(1, round(settings.lost_after_s / self.env.dt))
        self._actions = np.asarray(self.env.action_values, dtype=np.float64)
        self._greedy = greedy_numpy(load_agent(trained.path, actions=self.env.action_values).module[0].module) \
            if settings.policy == "dqn" else None
        self._locking = PhaseLockingController(self.env.action_values, -1, self.env.dt, gain=settings.phase_locking_gain,
                                               tau_s=settings.phase_locking_tau_s) if settings.policy == "phase_locking" else None
        self.phase, self.omega = 0.0, self.default_frequency
        self.sample = 0
        self.decisions = 0
        self.started = False
        self.present = np.zeros(self.n, dtype=bool)
        self.unmeasured = np.zeros(self.n, dtype=np.int64)
        self._following = False
        self._locked_for = 0  # samples since the present set last changed (the phase locking's restart)

    @property
    def rate(self) -> float:
        return 1.0 / self.env.dt

    def _presence(self, phases: np.ndarray, measured: np.ndarray) -> bool:
        """Update who is present; whether the agent follows the group (else: default frequency)."""
        has_phase = np.isfinite(phases)
        self.unmeasured = np.where(measured, 0, self.unmeasured + 1)
        starting = not self.started and bool(has_phase.all())
        self.started = self.started or starting
        present = has_phase & (self.unmeasured <= self.lost_after)
        changed = present != self.present
        if changed.any():
            self._locked_for = 0
            if self.started and not starting:
                for i in np.flatnonzero(changed):
                    seconds = self.settings.lost_after_s
                    self.warn(self.sample, f"participant {self.names[i]} " + (
                        "is back" if present[i] else f"lost (not measured for {seconds:g} s): leaves r and the observation"))
        self.present = present
        count = int(np.count_nonzero(present))
        following = self.started and count >= self.settings.min_participants
        if following != self._following and self.started:
            self.warn(self.sample, "following the group" if following else
                      f"group lost ({count} of {self.n} present, fewer than min_participants="
                      f"{self.settings.min_participants}): the agent moves at the default frequency {self.default_frequency:g} rad/s")
        if not following:
            self.omega = self.default_frequency
        self._following = following
        return following

    def _decide(self, group: np.ndarray) -> None:
        """The policy's frequency change on the present participants' phases and the agent's
        (on decision samples; the phase locking sees every sample)."""
        decision = self.sample % self.env.samples_per_decision == 0
        index = None
        if self._locking is not None:
            index = self._locking.act(group, self.omega, restart=self._locked_for == 0)
        elif self._greedy is not None and decision:  # the QValueActor's greedy action
            index = self._greedy(sync_observation_numpy(group, np.full_like(group, self.omega), -1))
        if decision and index is not None:
            self.omega = min(max(self.omega + float(self._actions[index]), self.env.omega_min), self.env.omega_max)
            self.decisions += 1

    def step(self, phases: np.ndarray, measured: np.ndarray) -> AgentSample:
        """The agent at this sample, then its oscillator advanced by one sample of ``env.dt``."""
        phases, measured = np.asarray(phases, dtype=np.float64), np.asarray(measured, dtype=bool)
        following = self._presence(phases, measured)
        present = phases[self.present]
        group = np.append(present, self.phase)
        if following:
            self._decide(group)
        r = float(order_parameter_numpy(group)) if len(present) else math.nan
        r_without = float(order_parameter_numpy(present)) if len(present) else math.nan
        out = AgentSample(self.phase, self.omega, r, r_without, int(np.count_nonzero(measured)), not following)
        self._advance(phases)
        self.sample += 1
        self._locked_for += 1
        return out

    def _advance(self, phases: np.ndarray) -> None:
        """θ_a over one sample of the env's dθ_a/dt: ω_a for an uncoupled agent (what the env's
        integrator gives its agent row), the env's integrator for ``policy=kuramoto``, with the
        participants' phases held over the sample (an absent one is put at θ_a: no pull)."""
        if not self.env.agent_coupled:
            self.phase = wrap_numpy(self.phase + self.env.dt * self.omega)
            return
        others = np.where(self.present, phases, self.phase)
        phase = torch.as_tensor(np.insert(others, self.env.controlled, self.phase))
        omega = torch.zeros_like(phase)
        omega[self.env.controlled] = self.omega
        self.phase = wrap_numpy(float(self.env.integrate(phase[None], omega[None])[0, self.env.controlled]))


class ModelRateResampler:
    """Input samples at ``rate_in`` -> samples at the estimator's ``rate`` (linear interpolation
    on the nominal time axes k / rate_in and n / rate, as ``OnlinePhaseEstimator.estimate``
    resamples a recording); a rate within 1 % of the estimator's passes through unchanged."""

    def __init__(self, rate_in: float, rate: float):
        if rate_in < rate * (1 - RATE_TOLERANCE):
            raise PhaseRLError(f"input at {rate_in:g} Hz, below the estimator's {rate:g} Hz; the agent needs >= {rate:g} Hz")
        self.rate_in, self.rate = float(rate_in), float(rate)
        self.passthrough = abs(rate_in - rate) <= RATE_TOLERANCE * rate
        self.k = 0
        self.tick = 0
        self.previous: np.ndarray | None = None

    def push(self, position: np.ndarray) -> list[np.ndarray]:
        """The estimator-rate samples that fall in (previous input sample, this one]."""
        if self.passthrough:
            self.k += 1
            return [position]
        now, out = self.k / self.rate_in, []
        while self.tick / self.rate <= now + 1e-9:
            weight = 1.0 if self.previous is None else (self.tick / self.rate - (self.k - 1) / self.rate_in) * self.rate_in
            if weight >= 1.0 - 1e-9:
                out.append(position)
            elif weight <= 1e-9:
                out.append(self.previous)
            else:
                out.append(self.previous + weight * (position - self.previous))
            self.tick += 1
        self.previous, self.k = position, self.k + 1
        return out

    def offset_s(self) -> float:
        """Seconds from the last estimator-rate sample to the last input sample (nominal)."""
        return 0.0 if self.passthrough else (self.k - 1) / self.rate_in - (self.tick - 1) / self.rate


class AgentLoop:
    """Participants' positions in, one :data:`COLUMNS` row per input sample out.

    ``stream`` is the :class:`PhaseStream` of the participants (its ``online`` estimator at the
    trained env's rate); ``rate_in`` the input's rate. The agent's motion is the paper's
    synthesis (``ellipse_from_phase``) around ``settings.centre_m``.
    """

    def __init__(self, stream: PhaseStream, trained: TrainedAgent, settings: AgentSettings, rate_in: float,
                 warn: Callable[[float, str], None] | None = None):
        rate = stream.online.rate
        if abs(trained.env_config["dt"] * rate - 1.0) > 1e-6:
            raise PhaseRLError(f"{trained.path}: trained at dt = {trained.env_config['dt']:g} s, but the estimator runs at "
                               f"{rate:g} Hz (dt = {1 / rate:g} s)")
        self.stream, self.settings = stream, settings
        self.resampler = ModelRateResampler(rate_in, rate)
        self.last_time = math.nan
        self.warn = warn or (lambda t, message: None)
        self.controller = AgentController(trained, stream.n, settings, lambda sample, text: self.warn(self.last_time, text),
                                          names=stream.layout.markers)
        self._buffer: list[np.ndarray] | None = []
        self.beta = np.array([settings.amplitude_m or FALLBACK_AMPLITUDE_M, 0.0, 0.0], dtype=np.float64)
        self.centre = np.array(settings.centre_m, dtype=np.float64)
        self.last: AgentSample | None = None

    def _match_amplitude(self, position: np.ndarray) -> None:
        """``amplitude_m=None``: the participants' mean (α, β) of the synthesis, once the estimator's
        calibration buffer is full (β from ``reference_parameters`` of each participant's buffer)."""
        self._buffer.append(position)
        if len(self._buffer) == self.stream.online.calibration_samples:
            buffers = torch.as_tensor(np.stack(self._buffer, 1))  # [n, l, 3]
            betas = [reference_parameters(b)[1] for b in buffers if torch.isfinite(b).all(-1).sum() >= 2]
            if betas:
                self.beta = torch.stack(betas).mean(0).numpy()
                self.warn(self.last_time, f"agent amplitude matched to the group: {float(self.beta[0]):.3f} m")
            self._buffer = None

    def step(self, position: np.ndarray, t: float) -> np.ndarray:
        """The row ``[9]`` of the input sample ``position [n, 3]`` (metres, NaN = occluded) at time ``t``."""
        self.last_time = t
        for sample in self.resampler.push(position):
            if self.settings.amplitude_m is None and self._buffer is not None:
                self._match_amplitude(sample)
            phases, measured = self.stream.step(sample, t)
            self.last = self.controller.step(phases, measured)
        if self.last is None:  # an input above the estimator's rate starts on a tick: never here
            raise PhaseRLError("no estimator sample yet")
        last = self.last
        phase = wrap_numpy(last.phase + last.frequency * self.resampler.offset_s())
        xyz = ellipse_from_phase_numpy(phase, self.centre, self.beta)
        return np.array([t, phase, last.frequency, *xyz, last.r, last.r_without_agent, last.measured], dtype=np.float64)
