"""TorchRL transforms between an env of oscillator phases and an agent.

The phase-estimation chain (``MotionSynthesis -> CalibrationBuffer -> PhaseEstimator``), the
agent's observation (``SyncObservation``), training noise (``PhaseNoise``) and the hold of the
agent's frequency until its phases are estimated (``HoldUntilObserved``). None of them knows
the Kuramoto env: they read and write tensordict keys, so they append to any env that emits
a ``phase`` key (docs/transforms.md). ``phase_rl.factories.build_chain`` builds them from the
YAML chain of ``phase_rl/conf/transforms``.
"""

import importlib

_MODULES = {
    "BaselineEstimator": "baseline",
    "CalibrationBuffer": "estimation",
    "MotionSynthesis": "estimation",
    "PhaseEstimator": "estimation",
    "HoldUntilObserved": "hold",
    "PhaseNoise": "phase_noise",
    "SyncObservation": "sync_observation",
}
__all__ = sorted(_MODULES)


def __getattr__(name: str):
    # lazy, so that the config schemas (phase_rl.transforms.config) load without torch
    if name in _MODULES:
        return getattr(importlib.import_module(f"phase_rl.transforms.{_MODULES[name]}"), name)
    raise AttributeError(name)
