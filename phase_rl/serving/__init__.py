"""Estimator serving: the streaming step (``step``), its backends (``backends``) and the online
API (``online.OnlinePhaseEstimator``, imported lazily so the step does not load the readers)."""

__all__ = ["OnlinePhaseEstimator"]


def __getattr__(name: str):
    if name == "OnlinePhaseEstimator":
        from phase_rl.serving.online import OnlinePhaseEstimator

        return OnlinePhaseEstimator
    raise AttributeError(name)
