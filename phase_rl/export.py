"""Export the streaming estimator for deployment: one step, state + sample -> state + phase.

    python -m phase_rl.export format=onnx|torchscript output=PATH [checkpoint=PATH]

The exported graph is :func:`phase_rl.serving.step.estimator_step` traced as it is (feature
step, normalisation, LSTM, gap extrapolation), so a game engine or a C++ program gets the
phases phase_rl's own evaluation gets. Inputs: ``calibrated [N, 3]`` (metres, NaN =
occluded) then the state tensors ``state_<name>`` of :data:`STATE_NAMES`; outputs:
``phase [N]``, ``measured [N]``, then ``next_state_<name>``. ``N`` (markers) is dynamic.
A JSON file beside the export (``PATH.json``) holds the names, shapes, dtypes, the model's
rate and the initial state of one marker; docs/export.md says how to calibrate.

The step itself and its serving backends live in :mod:`phase_rl.serving`.
"""

from __future__ import annotations

import json
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from phase_rl.errors import PhaseRLError, run_command
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.run import atomic_write, atomic_write_text
from phase_rl.serving.backends import FORMATS, interface, onnx_bytes, torchscript_module


@dataclass
class ExportConfig:
    format: str = "onnx"
    output: str = "???"
    checkpoint: str | None = None


def parse(argv: list[str]) -> ExportConfig:
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(ExportConfig), OmegaConf.from_dotlist(argv))
        if OmegaConf.is_missing(cfg, "output"):
            raise PhaseRLError("missing output=...; usage: python -m phase_rl.export format=onnx|torchscript output=PATH")
        cfg = OmegaConf.to_object(cfg)
    except OmegaConfBaseException as error:
        raise PhaseRLError(str(error).splitlines()[0]) from None
    if cfg.format not in FORMATS:
        raise PhaseRLError(f"format={cfg.format}: not one of {', '.join(FORMATS)}")
    return cfg


def export(cfg: ExportConfig) -> str:
    """Write the export and its interface JSON (both atomically); returns the summary line."""
    estimator = TrainedEstimator.load(cfg.checkpoint)
    output = Path(cfg.output)
    if cfg.format == "onnx":
        model = onnx_bytes(estimator)
        atomic_write(output, lambda handle: handle.write(model))
    else:
        module = torchscript_module(estimator)
        with warnings.catch_warnings():  # torch.jit is deprecated in favour of torch.export; libtorch still loads it
            warnings.simplefilter("ignore", DeprecationWarning)
            atomic_write(output, lambda handle: torch.jit.save(module, handle))
    spec = interface(estimator, cfg.format, cfg.checkpoint or "shipped")
    atomic_write_text(output.with_name(output.name + ".json"), json.dumps(spec, indent=2, allow_nan=False) + "\n")
    size = output.stat().st_size / 1024
    return f"{output}: {cfg.format} step of the estimator ({size:.0f} KB), interface in {output.name}.json"


def main(argv: list[str] | None = None) -> int:
    return run_command(lambda args: export(parse(args)), argv)


if __name__ == "__main__":
    sys.exit(main())
