"""Export the streaming estimator for deployment: one step, state + sample -> state + phase.

    python -m phase_rl.export format=onnx|torchscript output=PATH [checkpoint=PATH]

The exported graph is :func:`phase_rl.estimator.estimator_step` traced as it is (feature
step, normalisation, LSTM, gap extrapolation), so a game engine or a C++ program gets the
phases phase_rl's own evaluation gets. Inputs: ``calibrated [N, 3]`` (metres, NaN =
occluded) then the state tensors ``state_<name>`` of :data:`STATE_NAMES`; outputs:
``phase [N]``, ``measured [N]``, then ``next_state_<name>``. ``N`` (markers) is dynamic.
A JSON file beside the export (``PATH.json``) holds the names, shapes, dtypes, the model's
rate and the initial state of one marker; docs/export.md says how to calibrate.

:class:`OnnxStep` runs an ONNX export with onnxruntime and :class:`CompiledStep` the same
flat step through ``torch.compile``; they are the ``onnxruntime`` and ``compile`` backends of
:func:`phase_rl.estimator.step_function`.
"""

from __future__ import annotations

import io
import json
import logging
import math
import sys
import warnings
from dataclasses import dataclass, fields
from pathlib import Path

import torch
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from phase_rl.errors import PhaseRLError, run_command
from phase_rl.estimator import StreamState, estimator_step
from phase_rl.modules.estimator import TrainedEstimator
from phase_rl.run import atomic_write, atomic_write_text
from phase_rl.signal.features import FeatureState

log = logging.getLogger("phase_rl")

FEATURE_FIELDS = tuple(f.name for f in fields(FeatureState))
STREAM_FIELDS = tuple(f.name for f in fields(StreamState) if f.name != "features")
STATE_NAMES = FEATURE_FIELDS + STREAM_FIELDS
FORMATS = ("onnx", "torchscript")
ONNX_OPSET = 18


def state_tensors(state: StreamState) -> list[torch.Tensor]:
    """The state as a flat list, in :data:`STATE_NAMES` order."""
    return [getattr(state.features, name) for name in FEATURE_FIELDS] + [getattr(state, name) for name in STREAM_FIELDS]


def state_from_tensors(tensors) -> StreamState:
    """The inverse of :func:`state_tensors`."""
    tensors = list(tensors)
    features = FeatureState(**dict(zip(FEATURE_FIELDS, tensors[: len(FEATURE_FIELDS)])))
    return StreamState(features=features, **dict(zip(STREAM_FIELDS, tensors[len(FEATURE_FIELDS) :])))


class EstimatorStep(torch.nn.Module):
    """:func:`estimator_step` with flat tensor inputs and outputs, for tracing."""

    def __init__(self, estimator: TrainedEstimator):
        super().__init__()
        self.estimator = estimator.eval()

    def forward(self, calibrated: torch.Tensor, *state: torch.Tensor):
        phase, measured, new_state = estimator_step(self.estimator, state_from_tensors(state), calibrated)
        return (phase, measured, *state_tensors(new_state))


def _example(estimator: TrainedEstimator, n: int = 2) -> tuple[torch.Tensor, ...]:
    state = StreamState.initial(estimator, n, "cpu")
    return (torch.zeros(n, 3), *state_tensors(state))


def input_names() -> list[str]:
    return ["calibrated"] + [f"state_{name}" for name in STATE_NAMES]


def output_names() -> list[str]:
    return ["phase", "measured"] + [f"next_state_{name}" for name in STATE_NAMES]


def _batch_dim(name: str) -> int:
    return 1 if name in ("hidden", "cell") else 0  # the LSTM state is [layers, N, H]


def onnx_bytes(estimator: TrainedEstimator) -> bytes:
    """The ONNX model of one step (dynamic number of markers)."""
    estimator = estimator.cpu().eval()
    markers = torch.export.Dim("markers", min=2)
    shapes = ({0: markers}, tuple({_batch_dim(name): markers} for name in STATE_NAMES))  # (calibrated, *state)
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            EstimatorStep(estimator), _example(estimator), dynamo=True, opset_version=ONNX_OPSET,
            input_names=input_names(), output_names=output_names(), dynamic_shapes=shapes,
            verbose=False, optimize=True,
        )
        program.save(buffer)
    return buffer.getvalue()


def torchscript_module(estimator: TrainedEstimator) -> torch.jit.ScriptModule:
    """The TorchScript (traced, frozen) module of one step, loadable with libtorch's ``torch::jit::load``."""
    estimator = estimator.cpu().eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(EstimatorStep(estimator), _example(estimator), check_trace=False)
        return torch.jit.freeze(traced.eval())


def interface(estimator: TrainedEstimator, fmt: str, checkpoint: str) -> dict:
    """What a program needs beside the graph: names, shapes, rate and the initial state of one marker."""
    initial = state_tensors(StreamState.initial(estimator, 1, "cpu"))
    return {
        "format": fmt,
        "checkpoint": checkpoint,
        "rate_hz": estimator.rate,
        "window": estimator.config.window,
        "streaming": estimator.config.streaming,
        "inputs": [{"name": "calibrated", "shape": ["N", 3], "dtype": "float32"}]
        + [
            {"name": f"state_{name}", "shape": ["N" if i == _batch_dim(name) else s for i, s in enumerate(t.shape)],
             "dtype": str(t.dtype).removeprefix("torch.")}
            for name, t in zip(STATE_NAMES, initial)
        ],
        "outputs": output_names(),
        # null stands for NaN ("no phase yet"), which JSON cannot write
        "initial_state": {name: _json_values(t.squeeze(_batch_dim(name))) for name, t in zip(STATE_NAMES, initial)},
    }


def _json_values(tensor: torch.Tensor):
    values = tensor.tolist()
    return None if isinstance(values, float) and math.isnan(values) else values


class OnnxStep:
    """:func:`estimator_step` through onnxruntime (one thread), called like it:
    ``step(state, calibrated [N, 3]) -> (phase [N], measured [N], new state)`` on CPU tensors."""

    def __init__(self, model: bytes | str | Path):
        try:
            import onnxruntime
        except ImportError:
            raise PhaseRLError("backend=onnxruntime needs onnxruntime: pip install 'phase_rl[export]'") from None
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        source = model if isinstance(model, bytes) else str(model)
        self.session = onnxruntime.InferenceSession(source, options, providers=["CPUExecutionProvider"])
        self._inputs = input_names()
        self._outputs = output_names()

    def __call__(self, state: StreamState, calibrated: torch.Tensor):
        arrays = [calibrated.to(torch.float32).numpy()] + [t.numpy() for t in state_tensors(state)]  # no copies
        phase, measured, *new_state = (torch.from_numpy(a) for a in self.session.run(self._outputs, dict(zip(self._inputs, arrays))))
        return phase, measured, state_from_tensors(new_state)


class CompiledStep:
    """:func:`estimator_step` compiled by ``torch.compile`` (inductor: the feature step, LSTM
    cell and extrapolation fused into a few C++ loops), called like it. The first call per
    number of markers compiles (about 10 s; inductor caches the result across processes);
    on a CPU it needs a C++ compiler."""

    def __init__(self, estimator: TrainedEstimator):
        on_cpu = next(estimator.parameters()).device.type == "cpu"
        # on a CPU, a C++ wrapper around the kernels instead of a Python one: 20 % less per step
        self._module = torch.compile(EstimatorStep(estimator), dynamic=False, fullgraph=True,
                                     options={"cpp_wrapper": True} if on_cpu else None)

    def __call__(self, state: StreamState, calibrated: torch.Tensor):
        # any call may (re)trace, and tracing PhaseLSTM.step reads nn.LSTM's weights, which dynamo
        # only allows with allow_rnn; set directly, as torch._dynamo.config.patch costs ~30 us a call
        config = torch._dynamo.config
        allow_rnn, config.allow_rnn = config.allow_rnn, True
        try:
            phase, measured, *new_state = self._module(calibrated.to(torch.float32), *state_tensors(state))
        finally:
            config.allow_rnn = allow_rnn
        return phase, measured, state_from_tensors(new_state)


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
