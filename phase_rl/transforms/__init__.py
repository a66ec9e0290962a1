"""Transforms between the Kuramoto env and the agent."""

from phase_rl.transforms.hold import HoldUntilObserved
from phase_rl.transforms.phase_noise import PhaseNoise
from phase_rl.transforms.sync_observation import SyncObservation

__all__ = ["HoldUntilObserved", "PhaseNoise", "SyncObservation"]
