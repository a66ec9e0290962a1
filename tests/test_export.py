"""Export of the streaming estimator (ONNX, TorchScript) and the onnxruntime and compile backends."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from phase_rl.export import main
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.online import OnlinePhaseEstimator
from phase_rl.serving.step import calibrate, stream_phases
from phase_rl.signal.features import MIN_EVIDENCE

pytestmark = pytest.mark.slow  # ONNX and AOTInductor exports

onnxruntime = pytest.importorskip("onnxruntime")

CALIBRATION = 50


@pytest.fixture(scope="module")
def positions() -> np.ndarray:
    """Three markers, 12 s at 100 Hz, one of them occluded for 0.4 s: ``[T, 3, 3]``."""
    rng = np.random.default_rng(3)
    t = np.arange(1200) / 100.0
    markers = []
    for k, frequency in enumerate((0.5, 0.8, 1.1)):
        phase = 2 * np.pi * frequency * t + k
        xyz = np.stack([0.12 * np.cos(phase), 0.03 * np.sin(phase), 0.01 * np.cos(2 * phase)], -1) + [0.3, 1.0, 0.8]
        markers.append(xyz + rng.normal(0.0, 5e-4, xyz.shape))
    out = np.stack(markers, 1)
    out[500:540, 1] = np.nan
    return out


@pytest.fixture(scope="module")
def reference(positions):
    """Phases of phase_rl's own evaluation path (PyTorch), and the calibrated input it saw."""
    estimator = TrainedEstimator.load()
    calibrated, rotation = calibrate(torch.from_numpy(positions).transpose(0, 1), CALIBRATION)
    calibrated[:, : CALIBRATION - 1] = float("nan")
    phases, measured = stream_phases(estimator, calibrated, rotation, CALIBRATION)
    return calibrated.float(), rotation.float(), phases.numpy(), measured.numpy()


def _initial_state(spec: dict, n: int) -> list[np.ndarray]:
    """The initial state of ``n`` markers from the interface JSON, as a foreign program builds it."""
    state = []
    for entry in spec["inputs"][1:]:
        value = spec["initial_state"][entry["name"].removeprefix("state_")]
        value = np.asarray(np.nan if value is None else value, dtype=entry["dtype"])
        axis = entry["shape"].index("N")
        state.append(np.ascontiguousarray(np.repeat(np.expand_dims(value, axis), n, axis)))
    return state


def _assert_same_phases(phases: np.ndarray, expected: np.ndarray) -> None:
    assert np.array_equal(np.isnan(phases), np.isnan(expected))
    difference = np.angle(np.exp(1j * (phases - expected)))
    assert np.nanmax(np.abs(difference)) < 1e-4


@pytest.fixture(scope="module")
def onnx_export(tmp_path_factory):
    path = tmp_path_factory.mktemp("export") / "step.onnx"
    assert main(["format=onnx", f"output={path}"]) == 0
    return path


def _onnx_phases(path, calibrated: torch.Tensor, rotation: torch.Tensor,
                 samples: int = CALIBRATION) -> tuple[np.ndarray, np.ndarray]:
    """Phases and measured flags ``[N, T]`` of the export at ``path``, run by onnxruntime as a
    foreign program runs it: the initial state from the JSON, the calibration's rotation and
    the samples it was fitted on (at least ``MIN_EVIDENCE``, docs/export.md) put in."""
    spec = json.loads(path.with_name(path.name + ".json").read_text())
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]
    state = _initial_state(spec, calibrated.shape[0])
    frame = names.index("state_frame") - 1
    state[frame] = rotation.numpy().astype(state[frame].dtype)  # the calibration's rotation, in the state's dtype
    state[names.index("state_evidence") - 1][:] = max(samples, MIN_EVIDENCE)  # and what its samples stand for
    phases, measured = [], []
    for t in range(calibrated.shape[1]):
        phase, flag, *state = session.run(None, dict(zip(names, [calibrated[:, t].numpy(), *state])))
        phases.append(phase)
        measured.append(flag)
    return np.stack(phases, 1), np.stack(measured, 1)


def test_onnx_file_run_by_onnxruntime_gives_the_pytorch_phases(onnx_export, reference):
    calibrated, rotation, expected, expected_measured = reference
    spec = json.loads(onnx_export.with_name("step.onnx.json").read_text())
    assert spec["rate_hz"] == 100.0 and spec["inputs"][0]["name"] == "calibrated"
    phases, measured = _onnx_phases(onnx_export, calibrated, rotation)
    _assert_same_phases(phases, expected)
    assert np.array_equal(measured, expected_measured)


def test_onnx_export_of_the_half_cycle_centre_gives_the_pytorch_phases(tmp_path, reference):
    """A foreign program that sets only the frame and the evidence, as before, gets the half
    cycle's centre too: the step takes what the calibration stood for from the evidence."""
    estimator = TrainedEstimator.load()
    estimator.config.features.half_cycle_centre = True
    checkpoint, path = tmp_path / "half.pt", tmp_path / "half.onnx"
    estimator.save(checkpoint)
    assert main(["format=onnx", f"output={path}", f"checkpoint={checkpoint}"]) == 0
    calibrated, rotation, _, _ = reference
    expected, _ = stream_phases(TrainedEstimator.load(checkpoint), calibrated.double(), rotation.double(), CALIBRATION)
    expected = expected.numpy()
    estimator.config.features.half_cycle_centre = estimator.config.features.harmonic_centre = False
    without, _ = stream_phases(estimator, calibrated.double(), rotation.double(), CALIBRATION)
    assert np.nanmax(np.abs(np.angle(np.exp(1j * (expected - without.numpy()))))) > 0.01  # the option acts here
    _assert_same_phases(_onnx_phases(path, calibrated, rotation)[0], expected)


def test_onnx_export_of_the_harmonic_centre_gives_the_pytorch_phases(onnx_export, positions):
    """After a 3-sample buffer the shipped network's harmonic fit acts (Cramer's rule, no
    linalg), and the export run by onnxruntime gives its phases."""
    calibrated, rotation = calibrate(torch.from_numpy(positions).transpose(0, 1), 3)
    calibrated[:, :2] = float("nan")
    calibrated, rotation = calibrated.float(), rotation.float()
    estimator = TrainedEstimator.load()
    assert estimator.config.features.harmonic_centre
    expected, _ = stream_phases(estimator, calibrated.double(), rotation.double(), 3)
    estimator.config.features.harmonic_centre = False
    without, _ = stream_phases(estimator, calibrated.double(), rotation.double(), 3)
    assert np.nanmax(np.abs(np.angle(np.exp(1j * (expected.numpy() - without.numpy()))))) > 0.1  # the fit acts here
    _assert_same_phases(_onnx_phases(onnx_export, calibrated, rotation, samples=3)[0], expected.numpy())


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated")
def test_torchscript_file_gives_the_pytorch_phases(tmp_path, reference):
    calibrated, rotation, expected, _ = reference
    path = tmp_path / "step.pt"
    assert main(["format=torchscript", f"output={path}"]) == 0
    module = torch.jit.load(str(path))
    spec = json.loads((tmp_path / "step.pt.json").read_text())
    state = [torch.from_numpy(a) for a in _initial_state(spec, calibrated.shape[0])]
    names = [e["name"] for e in spec["inputs"][1:]]
    state[names.index("state_frame")] = rotation
    state[names.index("state_evidence")][:] = CALIBRATION
    phases = []
    for t in range(calibrated.shape[1]):
        phase, _, *state = module(calibrated[:, t], *state)
        phases.append(phase.numpy())
    _assert_same_phases(np.stack(phases, 1), expected)


@pytest.mark.parametrize("backend", ["onnxruntime", "compile"])
def test_fast_backends_step_like_the_torch_backend(positions, backend):
    torch_backend = OnlinePhaseEstimator.from_checkpoint(calibration_samples=CALIBRATION)
    fast_backend = OnlinePhaseEstimator.from_checkpoint(calibration_samples=CALIBRATION, backend=backend)
    for n, markers in ((3, positions), (1, positions[:, 1:2])):
        torch_backend.reset(n)
        fast_backend.reset(n)
        expected = np.stack([torch_backend.step(sample) for sample in markers])
        phases = np.stack([fast_backend.step(sample) for sample in markers])
        _assert_same_phases(phases, expected)
        assert np.array_equal(fast_backend.measured.numpy(), torch_backend.measured.numpy())


def test_bad_format_and_missing_checkpoint_fail_in_one_line_and_write_nothing(tmp_path, capsys):
    assert main(["format=tflite", f"output={tmp_path / 'a.onnx'}"]) == 2
    assert main(["format=onnx", f"output={tmp_path / 'b.onnx'}", f"checkpoint={tmp_path / 'none.pt'}"]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert errors[0] == "error: format=tflite: not one of onnx, torchscript"
    assert errors[1].startswith("error: ") and "none.pt" in errors[1] and "not found" in errors[1]
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(Exception, match="backend=tpu"):
        OnlinePhaseEstimator.from_checkpoint(backend="tpu")


def test_the_default_backend_is_the_compiled_step_where_a_compiler_is_present(monkeypatch, caplog):
    """``auto`` (the default of OnlinePhaseEstimator and of the stream and agent commands):
    ``compile`` with a C++ compiler on the PATH, else ``torch``, said in the log."""
    from phase_rl.serving import backends

    monkeypatch.setattr(backends.shutil, "which", lambda name: "/usr/bin/" + name if name == "g++" else None)
    assert backends.compiler_available() and backends.resolve_backend("auto") == "compile"
    assert isinstance(OnlinePhaseEstimator.from_checkpoint()._step, backends.CompiledStep)  # (compiles at reset)
    monkeypatch.setattr(backends.shutil, "which", lambda name: None)
    monkeypatch.delenv("CXX", raising=False)
    with caplog.at_level("INFO", logger="phase_rl"):
        online = OnlinePhaseEstimator.from_checkpoint()
    assert online.backend == "torch" and not isinstance(online._step, backends.CompiledStep)
    assert "no C++ compiler" in caplog.text
    assert backends.resolve_backend("onnxruntime") == "onnxruntime"  # a named backend is kept


def test_packed_state_holds_every_state_tensor_exactly():
    """The compile backend's one-tensor state: unpacking a packed state gives back every
    tensor of the StreamState, with its shape and dtype (counts, flags and NaN included)."""
    from phase_rl.serving.backends import STATE_NAMES, StateLayout, state_tensors
    from phase_rl.serving.step import StreamState, estimator_step

    estimator = TrainedEstimator.load()
    state = StreamState.initial(estimator, 3, "cpu", calibration_samples=20)
    for sample in torch.randn(40, 3, 3) * 0.1:
        _, _, state = estimator_step(estimator, state, sample)
    state.features.gap[1] = 123_456  # a long occlusion
    layout = StateLayout(StreamState.initial(estimator, 1, "cpu"))
    packed = layout.pack(state)
    assert packed.shape[0] == 3 and packed.dtype == torch.float32
    for name, original, restored in zip(STATE_NAMES, state_tensors(state), state_tensors(layout.unpack(packed))):
        assert restored.shape == original.shape and restored.dtype == original.dtype, name
        assert torch.equal(restored.nan_to_num(-7.0), original.nan_to_num(-7.0)), name


def test_the_compiled_step_is_cached_on_disk_and_reused(positions, tmp_path, monkeypatch):
    """The first compile backend of a machine compiles and caches its package; a later one (a
    new process, here a new estimator object) loads it without compiling and steps alike."""
    from phase_rl.serving import backends

    monkeypatch.setenv("PHASE_RL_CACHE", str(tmp_path))
    first = OnlinePhaseEstimator.from_checkpoint(calibration_samples=CALIBRATION, backend="compile")
    first.reset(3)
    expected = np.stack([first.step(sample) for sample in positions[:300]])
    assert len(list((tmp_path / "compiled").glob("step-*.pt2"))) == 1

    def no_compiling(*args, **kwargs):
        raise AssertionError("compiled again despite the cache")

    monkeypatch.setattr(backends.torch._inductor, "aoti_compile_and_package", no_compiling)
    second = OnlinePhaseEstimator.from_checkpoint(calibration_samples=CALIBRATION, backend="compile")
    second.reset(3)
    phases = np.stack([second.step(sample) for sample in positions[:300]])
    assert np.array_equal(np.isnan(phases), np.isnan(expected)) and np.allclose(phases, expected, equal_nan=True, atol=0)
    second.reset(5)  # one graph for any number of markers: still no compiling
    assert np.isfinite(np.stack([second.step(np.tile(sample[:1], (5, 1))) for sample in positions[:300]])[-1]).all()
    assert len(list((tmp_path / "compiled").glob("step-*.pt2"))) == 1
