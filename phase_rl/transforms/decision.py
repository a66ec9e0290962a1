"""One closed-loop decision as one compiled graph: the estimated-phase chain and the DQN policy.

    phase, omega [B, M] -> synthesis -> calibration -> estimator -> sync observation -> Q-net
                        -> action [B] (held until observed, when the chain holds)

:class:`CompiledDecision` runs what ``actor(env.transform(sample))`` runs on an env made with
``transforms=estimated_phase``: the same functions (``ellipse_from_phase``,
``Calibration.apply``, ``estimator_step``, ``sync_observation``, the agent's MLP), the same
noise draws and the same transform states, which it advances so that the env can go on
stepping through its chain. Once every calibration buffer is full they are fused by
AOTInductor into one graph, called with no Python between the stages; before that (and
after a reset, until the buffers are full again) it runs the chain and the actor as they are.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, TransformedEnv
from torchrl.modules import QValueActor

from phase_rl.errors import PhaseRLError
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.backends import CompiledStep, StateLayout, aot_compile
from phase_rl.serving.step import estimator_step
from phase_rl.signal.calibration import Calibration
from phase_rl.signal.motion import ellipse_from_phase
from phase_rl.transforms.estimation import (
    CalibrationBuffer,
    MotionSynthesis,
    PhaseEstimator,
)
from phase_rl.transforms.hold import HoldUntilObserved
from phase_rl.transforms.sync_observation import SyncObservation, sync_observation


class DecisionGraph(torch.nn.Module):
    """``(phase, omega [B, M], noise [B, M, 3], centre [B, M, 3], rotation [B, M, 3, 3], state
    [B M, S]) -> (action [B], observation [B, 3], state)``, every buffer full; ``noise`` is the
    synthesis's standard-normal draw; ``hold``: the action of an env not yet observed (None: none);
    ``agent_phase_known``: the agent's own phase in the observation is ``phase``'s."""

    def __init__(self, synthesis: MotionSynthesis, estimator: TrainedEstimator, layout: StateLayout,
                 qnet: torch.nn.Module, controlled: int, hold: int | None = None, agent_phase_known: bool = False):
        super().__init__()
        self.agent_phase_known = agent_phase_known
        self.register_buffer("alpha", synthesis.alpha.clone())
        self.register_buffer("beta", synthesis.beta.clone())
        self.noise_m = synthesis.noise_m
        self.estimator = estimator
        self.layout = layout
        self.qnet = qnet
        self.controlled = controlled
        self.hold = hold

    def forward(self, phase, omega, noise, centre, rotation, state):
        position = ellipse_from_phase(phase.float(), self.alpha, self.beta) + self.noise_m * noise  # MotionSynthesis
        calibrated = Calibration(centre, rotation, None).apply(position.double()).float()  # CalibrationBuffer
        phase_est, _, state = estimator_step(self.estimator, self.layout.unpack(state), calibrated.reshape(-1, 3))
        phase_est = phase_est.reshape(phase.shape)
        observed = torch.isfinite(phase_est).all(-1)
        phase_est = torch.nan_to_num(phase_est, nan=0.0)  # PhaseEstimator
        observation = sync_observation(phase_est, omega, self.controlled,
                                       phase if self.agent_phase_known else None)  # SyncObservation
        action = self.qnet(observation).argmax(-1)  # QValueActor, categorical
        if self.hold is not None:  # HoldUntilObserved
            action = torch.where(observed, action, torch.full_like(action, self.hold))
        return action, observation, self.layout.pack(state)


FUSABLE = (MotionSynthesis, CalibrationBuffer, PhaseEstimator, SyncObservation, HoldUntilObserved)


def fusable_chain(transforms: list) -> tuple:
    """``(synthesis, buffer, estimator, sync, hold or None)`` of a chain the graph can fuse:
    MotionSynthesis -> CalibrationBuffer -> PhaseEstimator -> SyncObservation [-> HoldUntilObserved],
    each reading what the one before writes. Anything else: a PhaseRLError naming what cannot be fused."""
    for position, transform in enumerate(transforms):
        expected = FUSABLE[position] if position < len(FUSABLE) else None
        if type(transform) is not expected:
            wanted = expected.__name__ if expected else "nothing"
            raise PhaseRLError(f"CompiledDecision: cannot fuse transform {position} ({type(transform).__name__}); "
                               f"the fusable chain (estimated_phase) has {wanted} there")
    if isinstance(transforms[0], MotionSynthesis) and transforms[0].waveform is not None:
        raise PhaseRLError("CompiledDecision: cannot fuse transform 0 (MotionSynthesis with human-like strokes); "
                           "the fused graph synthesises the ellipse")
    if len(transforms) < 4:
        raise PhaseRLError(f"CompiledDecision: the chain ends after {len(transforms)} transforms; it needs "
                           "MotionSynthesis, CalibrationBuffer, PhaseEstimator and SyncObservation")
    synthesis, buffer, estimation, sync = transforms[:4]
    wiring = [(synthesis.out_keys[0], buffer.in_keys[0]), (buffer.out_keys[0], estimation.in_keys[0]),
              (estimation.out_keys[0], sync.phase_key)]
    for written, read in wiring:
        if written != read:
            raise PhaseRLError(f"CompiledDecision: the chain writes {written!r} where the next transform reads {read!r}")
    if sync.agent_phase_key not in (None, synthesis.in_keys[0]):
        raise PhaseRLError(f"CompiledDecision: the agent's own phase must be estimated or the env's "
                           f"{synthesis.in_keys[0]!r}, got {sync.agent_phase_key!r}")
    return synthesis, buffer, estimation, sync, transforms[4] if len(transforms) == 5 else None


class CompiledDecision:
    """``decision(sample) -> action [B]`` for a sample of the base env (``phase``, ``omega``).

    ``env`` must carry the ``estimated_phase`` chain (MotionSynthesis -> CalibrationBuffer ->
    PhaseEstimator -> SyncObservation) with ``transforms.backend=compile``, and ``actor`` be a
    categorical ``QValueActor`` reading its observation. The graph compiles on the first fused
    call (10-30 s).
    """

    def __init__(self, env: TransformedEnv, actor: QValueActor):
        transforms = list(env.transform) if isinstance(env.transform, Compose) else [env.transform]
        self.synthesis, self.buffer, self.estimation, self.sync, self.hold = fusable_chain(transforms)
        if not isinstance(self.estimation.step, CompiledStep):
            raise PhaseRLError("CompiledDecision: needs transforms.backend=compile (the estimator's packed state)")
        if actor.in_keys != [self.sync.out_key]:
            raise PhaseRLError(f"CompiledDecision: the actor reads {actor.in_keys}, not the sync observation {self.sync.out_key!r}")
        self.env, self.actor = env, actor
        self.graph = DecisionGraph(self.synthesis, self.estimation.estimator, self.estimation.step.layout,
                                   actor[0].module, self.sync.controlled,
                                   None if self.hold is None else self.hold.hold,
                                   self.sync.agent_phase_key is not None).eval()
        self._compiled: dict[tuple, object] = {}
        self.observation: torch.Tensor | None = None  # the agent's last observation [B, 3], for logging

    @torch.no_grad()
    def __call__(self, sample: TensorDictBase) -> torch.Tensor:
        if self.estimation.state is None or not self.buffer.all_full or self.estimation.framed is None \
                or not bool(self.estimation.framed.all()):
            decided = self.actor(self.env.transform(sample.copy()))  # still calibrating: the chain itself
            self.observation = decided.get(self.sync.out_key)
            return decided.get("action") if self.hold is None else self.hold.inv(decided).get("action")
        phase, omega = sample.get(self.synthesis.in_keys[0]), sample.get(self.sync.omega_key)
        shape = (*phase.shape, 3)
        if self.synthesis.noise_m > 0:  # the draw MotionSynthesis makes, from its generator
            noise = torch.randn(shape, generator=self.synthesis.generator_on(phase.device), device=phase.device)
        else:
            noise = torch.zeros(shape, device=phase.device)
        inputs = [phase, omega, noise, self.buffer.calibration.centre, self.buffer.calibration.rotation, self.estimation.state]
        key = (phase.shape, phase.device)
        if key not in self._compiled:
            self._compiled[key] = aot_compile(self.graph, tuple(inputs))
        action, self.observation, self.estimation.state = self._compiled[key].run(inputs)
        return action
