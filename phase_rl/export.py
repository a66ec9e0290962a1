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

import sys
from dataclasses import dataclass
from pathlib import Path

from phase_rl import cli
from phase_rl.cli import option
from phase_rl.errors import PhaseRLError

#: The export formats (phase_rl.serving.backends.FORMATS, named here so that the arguments are
#: checked before torch loads) and the modules each needs beyond torch.
FORMATS = ("onnx", "torchscript")
NEEDS = {"onnx": ("onnx", "onnxscript"), "torchscript": ()}


@dataclass
class ExportConfig:
    format: str = option("onnx", "onnx (extra phase_rl[export]) or torchscript")
    output: str = option("???", "the file to write; the interface JSON goes beside it as OUTPUT.json")
    checkpoint: str | None = option(None, "estimator checkpoint; null: the one shipped with phase_rl")


COMMAND = cli.Command(
    "export",
    __doc__,
    ExportConfig,
    examples=(
        "python -m phase_rl.export format=onnx output=phase_step.onnx",
        "python -m phase_rl.export format=torchscript output=phase_step.pt",
        "python -m phase_rl.export output=finetuned.onnx checkpoint=outputs/estimator/RUN/checkpoints/estimator.pt",
    ),
)


def parse(argv: list[str]) -> ExportConfig:
    cfg = cli.parse(COMMAND, argv)
    if cfg.format not in FORMATS:
        raise PhaseRLError(f"format={cfg.format}: not one of {', '.join(FORMATS)}")
    return cfg


def check(cfg: ExportConfig) -> str | None:
    """Before torch loads: the format's extra, the checkpoint, both output paths. Returns a
    note for the summary (the output's folder is created) or None."""
    cli.require(NEEDS[cfg.format], f"format={cfg.format}", "export")
    cli.check_checkpoint("checkpoint", cfg.checkpoint)
    cli.check_output("output", cfg.output + ".json")
    return cli.check_output("output", cfg.output)


def _onnx_model(estimator) -> bytes:
    from phase_rl.serving.backends import onnx_bytes

    try:
        return onnx_bytes(estimator)
    except ImportError as error:  # installed but broken (or blocked): the same advice
        raise PhaseRLError(f'format=onnx needs onnx and onnxscript: pip install "phase_rl[export]" ({error})') from None


def export(cfg: ExportConfig) -> str:
    """Write the export and its interface JSON (both atomically); returns the summary line."""
    note = check(cfg)
    import json
    import warnings

    import torch

    from phase_rl.modules.lstm import TrainedEstimator
    from phase_rl.run import atomic_write, atomic_write_text
    from phase_rl.serving.backends import interface, torchscript_module

    estimator = TrainedEstimator.load(cfg.checkpoint)
    output = Path(cfg.output)
    if cfg.format == "onnx":
        model = _onnx_model(estimator)
        atomic_write(output, lambda handle: handle.write(model))
    else:
        module = torchscript_module(estimator)
        with warnings.catch_warnings():  # torch.jit is deprecated in favour of torch.export; libtorch still loads it
            warnings.simplefilter("ignore", DeprecationWarning)
            atomic_write(output, lambda handle: torch.jit.save(module, handle))
    spec = interface(estimator, cfg.format, cfg.checkpoint or "shipped")
    atomic_write_text(output.with_name(output.name + ".json"), json.dumps(spec, indent=2, allow_nan=False) + "\n")
    size = output.stat().st_size / 1024
    return (
        f"{output}: {cfg.format} step of the estimator ({size:.0f} KB), interface in {output.name}.json"
        + (f"; {note}" if note else "")
    )


def main(argv: list[str] | None = None) -> int:
    return cli.main(COMMAND, lambda args: export(parse(args)), argv)


if __name__ == "__main__":
    sys.exit(main())
