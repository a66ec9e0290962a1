"""Estimator serving: the streaming step, its backends, and the online API."""

from phase_rl.serving.online import OnlinePhaseEstimator

__all__ = ["OnlinePhaseEstimator"]
