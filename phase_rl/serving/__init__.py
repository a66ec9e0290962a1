"""Estimator serving: the streaming step (``step``), its backends (``backends``) and the online
API (``online.OnlinePhaseEstimator``, imported lazily so the step does not load the readers)."""

__all__ = ["BACKENDS", "OnlinePhaseEstimator"]

#: The streaming step's backends (``backends.step_function``); here, without torch, so that the
#: commands check a ``backend=`` before they load it.
BACKENDS = ("auto", "torch", "compile", "onnxruntime")


def __getattr__(name: str):
    if name == "OnlinePhaseEstimator":
        from phase_rl.serving.online import OnlinePhaseEstimator

        return OnlinePhaseEstimator
    raise AttributeError(name)
