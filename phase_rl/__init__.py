"""phase_rl: online phase estimation of human oscillatory motion and RL control of synchrony."""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["OnlinePhaseEstimator", "Trajectory", "PhaseRLError"]


def __getattr__(name: str):
    # Lazy imports keep `import phase_rl` light (no torchrl import for the readers).
    if name == "OnlinePhaseEstimator":
        from phase_rl.serving.online import OnlinePhaseEstimator

        return OnlinePhaseEstimator
    if name == "Trajectory":
        from phase_rl.data.trajectory import Trajectory

        return Trajectory
    if name == "PhaseRLError":
        from phase_rl.errors import PhaseRLError

        return PhaseRLError
    raise AttributeError(name)
