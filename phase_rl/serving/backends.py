"""The serving backends of the streaming step: eager, compiled ahead of time, and ONNX.

:class:`OnnxStep` runs an ONNX export of :func:`phase_rl.serving.step.estimator_step` with
onnxruntime and :class:`CompiledStep` the same step compiled by AOTInductor on a packed
state; with the eager :class:`phase_rl.serving.step.EagerStep` they are the ``torch``,
``onnxruntime`` and ``compile`` backends of :func:`step_function`. ``onnx_bytes`` and
``torchscript_module`` are what ``python -m phase_rl.export`` writes.
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import io
import logging
import math
import os
import platform
import shutil
import sys
import tempfile
import warnings
from dataclasses import fields
from pathlib import Path

import torch

from phase_rl.errors import PhaseRLError
from phase_rl.modules.lstm import TrainedEstimator, state_digest
from phase_rl.serving import BACKENDS
from phase_rl.serving.step import (
    DTYPE,
    EagerStep,
    StreamState,
    estimator_step,
)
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


class OnnxStep(EagerStep):
    """:func:`estimator_step` through onnxruntime (one thread): the ``onnxruntime`` backend, on
    CPU tensors; its state is a :class:`StreamState`, as the eager backend's."""

    def __init__(self, estimator: TrainedEstimator, model: bytes | str | Path):
        super().__init__(estimator)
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


class StateLayout:
    """A :class:`StreamState` as one float32 row per trajectory, ``[N, S]``: each state tensor
    flattened (batch first), in :data:`STATE_NAMES` order, counts and flags as floats (exact
    up to 2**24 samples, 46 h at 100 Hz), float64 tensors (the harmonic fit's sums) as the
    bits of two float32 each. What the ``compile`` backend passes in and out instead of 25
    tensors: each tensor crossing a compiled graph's boundary costs about 1 us."""

    def __init__(self, template: StreamState):
        tensors = state_tensors(template)
        self.shapes = [t.shape[:_batch_dim(name)] + t.shape[_batch_dim(name) + 1 :] for name, t in zip(STATE_NAMES, tensors)]
        self.dtypes = [t.dtype for t in tensors]
        self.sizes = [math.prod(shape) * (2 if dtype == torch.float64 else 1)
                      for shape, dtype in zip(self.shapes, self.dtypes)]

    def pack(self, state: StreamState) -> torch.Tensor:
        rows = [t.movedim(_batch_dim(name), 0) for name, t in zip(STATE_NAMES, state_tensors(state))]
        return torch.cat([_as_float32(t.reshape(t.shape[0], -1)) for t in rows], 1)

    def unpack(self, packed: torch.Tensor) -> StreamState:
        chunks = packed.split(self.sizes, 1)
        return state_from_tensors(
            _from_float32(chunk, dtype).reshape(packed.shape[0], *shape).movedim(0, _batch_dim(name))
            for name, chunk, shape, dtype in zip(STATE_NAMES, chunks, self.shapes, self.dtypes)
        )


def _as_float32(rows: torch.Tensor) -> torch.Tensor:
    """``rows [N, k]`` as float32 columns: float64 as the bits of two float32 (exactly; copied
    first, as :func:`_from_float32` says why), others cast."""
    if rows.dtype == torch.float64:
        return rows.clone(memory_format=torch.contiguous_format).view(DTYPE)
    return rows.to(DTYPE)


def _from_float32(columns: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The inverse of :func:`_as_float32` for a tensor of ``dtype`` (a float64 one copied first:
    reinterpreting needs an even offset and row stride, which a chunk of the packed row may lack)."""
    if dtype == torch.float64:
        return columns.clone(memory_format=torch.contiguous_format).view(torch.float64)
    return columns.to(dtype)


class PackedStep(torch.nn.Module):
    """:func:`estimator_step` on a packed state: ``(calibrated [N, 3], state [N, S]) ->
    (phase [N], measured [N], state [N, S])``, for compiling."""

    def __init__(self, estimator: TrainedEstimator, layout: StateLayout):
        super().__init__()
        self.estimator = estimator.eval()
        self.layout = layout

    def forward(self, calibrated: torch.Tensor, state: torch.Tensor):
        phase, measured, new_state = estimator_step(self.estimator, self.layout.unpack(state), calibrated)
        return phase, measured, self.layout.pack(new_state)


def aot_compile(module: torch.nn.Module, example_inputs: tuple[torch.Tensor, ...], cached: Path | None = None,
                dynamic_shapes=None):
    """``module`` compiled ahead of time by AOTInductor for inputs shaped as ``example_inputs``
    (``dynamic_shapes``: as ``torch.export.export`` takes them);
    returns the package loader, called as ``loader.run([inputs]) -> [outputs]`` (the call of
    ``AOTICompiledModel`` without its pytree (un)flattening, a few us per tensor).

    ``cached``: the package's path on disk. Loaded from there when it exists; otherwise
    compiled, then written there (atomically; an unwritable folder only skips the writing)."""
    if cached is not None and cached.is_file():
        return torch._inductor.aoti_load_package(str(cached)).loader
    with warnings.catch_warnings(), tempfile.TemporaryDirectory() as directory:
        warnings.simplefilter("ignore")
        program = torch.export.export(module, example_inputs, dynamic_shapes=dynamic_shapes, strict=False)
        package = torch._inductor.aoti_compile_and_package(program, package_path=str(Path(directory) / "graph.pt2"))
        if cached is not None:
            try:
                cached.parent.mkdir(parents=True, exist_ok=True)
                partial = cached.with_suffix(f".{os.getpid()}.partial")
                shutil.copyfile(package, partial)
                partial.replace(cached)
            except OSError as error:
                log.warning("compile backend: cannot cache the compiled step in %s (%s)", cached.parent, error)
        return torch._inductor.aoti_load_package(package).loader


STEP_PACKAGES = ("phase_rl.modules", "phase_rl.serving", "phase_rl.signal")  # the code a compiled step is traced from


@functools.cache
def step_source_digest() -> str:
    """The sha256 of the source files of ``STEP_PACKAGES``: a compiled step is the code it was
    traced from, so another version of that code (an upgrade, a local edit) compiles anew."""
    digest = hashlib.sha256()
    for name in STEP_PACKAGES:
        for path in sorted(Path(importlib.import_module(name).__file__).parent.glob("*.py")):
            digest.update(f"{name}.{path.stem}".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def compiled_cache_path(estimator: TrainedEstimator, device: torch.device) -> Path:
    """Where the compiled step of ``estimator`` on ``device`` (any number of trajectories) is cached:
    ``$PHASE_RL_CACHE`` (default ``~/.cache/phase_rl``) ``/compiled/<key>.pt2``, the key a hash
    of the weights and config, the step's source (:func:`step_source_digest`), the torch version,
    the machine and the device, so that a package is only reused where it was built for."""
    digest = state_digest(estimator)
    digest.update(repr((estimator.config, estimator.normaliser, estimator.rate)).encode())
    digest.update(step_source_digest().encode())
    digest.update(f"{torch.__version__}|{platform.machine()}|{platform.processor()}|{sys.version_info[:2]}".encode())
    digest.update(f"dynamic|{device}".encode())
    root = Path(os.environ.get("PHASE_RL_CACHE") or Path.home() / ".cache" / "phase_rl").expanduser()
    return root / "compiled" / f"step-{digest.hexdigest()[:24]}.pt2"


class CompiledStep(EagerStep):
    """:func:`estimator_step` compiled ahead of time by AOTInductor: the ``compile`` backend.

    The feature step, LSTM cell and extrapolation become a few fused C++ loops around three
    matrix products, called without Python or guards in between. Its state is one packed
    tensor (:class:`StateLayout`). One graph serves any number of trajectories: the first call
    on a machine compiles it (about a minute on 2 cores) and caches the package on disk
    (:func:`compiled_cache_path`), so that later calls and processes load it instead (tens of
    ms); it needs a C++ compiler (:func:`compiler_available`).
    """

    def __init__(self, estimator: TrainedEstimator):
        super().__init__(estimator.eval())
        device = next(estimator.parameters()).device
        self.layout = StateLayout(StreamState.initial(estimator, 1, device))
        self._compiled: dict[torch.device, object] = {}

    def __call__(self, state: torch.Tensor, calibrated: torch.Tensor):
        n = state.shape[0]
        if n == 1:  # the graph takes two or more rows (a dimension of 1 would be specialised away)
            phase, measured, state = self(torch.cat([state, state]), torch.cat([calibrated, calibrated]))
            return phase[:1], measured[:1], state[:1]
        inputs = [calibrated.to(DTYPE), state]
        if state.device not in self._compiled:
            self._compiled[state.device] = self._load_or_compile(tuple(inputs))
        return tuple(self._compiled[state.device].run(inputs))

    def _load_or_compile(self, example: tuple[torch.Tensor, torch.Tensor]):
        cached = compiled_cache_path(self.estimator, example[1].device)
        if not cached.is_file():
            log.warning("backend=compile: compiling the estimator's step for this machine, once (about a minute); "
                        "cached in %s", cached.parent)
        markers = torch.export.Dim("markers", min=2)
        return aot_compile(PackedStep(self.estimator, self.layout), example, cached, ({0: markers}, {0: markers}))

    def initial(self, n: int, device=None, calibration_samples=None) -> torch.Tensor:
        return self.layout.pack(super().initial(n, device, calibration_samples))

    def view(self, state: torch.Tensor) -> StreamState:
        return self.layout.unpack(state)

    def with_frame(self, state: torch.Tensor, frame: torch.Tensor, start=None, where=None) -> torch.Tensor:
        return self.layout.pack(super().with_frame(self.view(state), frame, start, where))

    def calibrated_by(self, state: torch.Tensor, rotation: torch.Tensor, samples, start=None) -> torch.Tensor:
        return self.layout.pack(super().calibrated_by(self.view(state), rotation, samples, start))

    def reset_where(self, state: torch.Tensor, mask: torch.Tensor, calibration_samples=None) -> torch.Tensor:
        return self.update_where(state, mask, self.initial(state.shape[0], state.device, calibration_samples))

    def update_where(self, state: torch.Tensor, mask: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        return torch.where(mask.unsqueeze(-1), other, state)


def compiler_available() -> bool:
    """Whether a C++ compiler is on the PATH (``$CXX``, ``c++``, ``g++`` or ``clang++``), which
    AOTInductor needs to compile the step."""
    return any(name and shutil.which(name) for name in (os.environ.get("CXX"), "c++", "g++", "clang++"))


def resolve_backend(backend: str) -> str:
    """``auto``: ``compile`` where a C++ compiler is present, else ``torch`` (said once, in the
    log); any other backend as it is."""
    if backend != "auto":
        return backend
    if compiler_available():
        return "compile"
    log.info("backend=auto: no C++ compiler on this machine, so the eager step (backend=torch); "
             "install one (g++) for the compiled step, several times faster")
    return "torch"


def step_function(estimator: TrainedEstimator, backend: str = "auto") -> EagerStep:
    """:func:`estimator_step` of ``estimator``, run by ``backend``: ``auto`` (the default:
    ``compile`` where a C++ compiler is present, else ``torch``), ``torch`` (eager, any device),
    ``compile`` (compiled ahead of time by AOTInductor, about a minute on the first call of a
    machine, then loaded from the disk cache; the fastest) or ``onnxruntime`` (the step exported
    to ONNX once, a few seconds; CPU). All have :class:`EagerStep`'s methods and give the same
    phases to float tolerance."""
    backend = resolve_backend(backend)
    if backend == "torch":
        return EagerStep(estimator)
    if backend == "compile":
        return CompiledStep(estimator)
    if backend == "onnxruntime":
        if next(estimator.parameters()).device.type != "cpu":
            raise PhaseRLError("backend=onnxruntime runs on the CPU: load the estimator with device='cpu'")
        return OnnxStep(estimator, onnx_bytes(estimator))
    raise PhaseRLError(f"backend={backend}: not one of {', '.join(BACKENDS)}")
