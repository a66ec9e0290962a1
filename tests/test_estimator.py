"""The streaming estimator: one code path for training windows, evaluation and `.step`."""

import numpy as np
import pytest
import torch
from helpers import untrained

from phase_rl.data.windows import gather_windows, window_indices
from phase_rl.errors import CheckpointError, PhaseRLError
from phase_rl.modules.lstm import TrainedEstimator, sincos_to_phase
from phase_rl.serving import backends
from phase_rl.serving.online import OnlinePhaseEstimator
from phase_rl.serving.step import (
    calibrate,
    estimate_offline,
    stream_phases,
    trajectory_features,
)
from phase_rl.signal.config import FeatureConfig


@pytest.mark.parametrize("streaming", [False, True])
@pytest.mark.parametrize("samples", [20, pytest.param(200, marks=pytest.mark.slow)])
def test_step_by_step_equals_offline_evaluation(make_oscillation, streaming, samples):
    estimator = untrained(streaming=streaming)
    positions = np.stack([make_oscillation(seed=s, frequency=0.3 + 0.3 * s) for s in range(3)])
    positions[1, 400:430] = np.nan  # an occlusion
    offline, measured = estimate_offline(estimator, torch.from_numpy(positions), samples)

    online = OnlinePhaseEstimator(estimator, calibration_samples=samples, backend="torch")
    online.reset(3)
    stepped = np.stack([online.step(positions[:, t]) for t in range(positions.shape[1])], 1)

    assert np.isnan(stepped[:, : samples + 9]).all()
    np.testing.assert_allclose(stepped, offline.numpy(), atol=1e-6, equal_nan=True)
    assert np.isfinite(stepped[:, samples + 10 :]).all()  # nothing is NaN after warm-up, gap included
    assert not measured[1, 400:430].any() and measured[1, 460:].all()


def test_training_windows_are_what_the_stream_sees(make_oscillation):
    """The windows the trainer gathers give the phases the streaming step outputs."""
    estimator = untrained()
    positions = torch.from_numpy(np.stack([make_oscillation(seed=s) for s in range(2)]))
    calibrated, frame = calibrate(positions, None)
    raw, valid = trajectory_features(calibrated, estimator.rate, estimator.config.features, frame)
    index = window_indices(valid, torch.zeros(valid.shape), estimator.config.window)
    with torch.no_grad():
        windows = estimator.normalise(gather_windows(raw, index, estimator.config.window))
        from_windows = sincos_to_phase(estimator.network.window_output(windows))
    streamed, measured = stream_phases(estimator, calibrated, frame)
    assert measured[index[:, 0], index[:, 1]].all()
    torch.testing.assert_close(from_windows, streamed[index[:, 0], index[:, 1]], atol=1e-6, rtol=0)


@pytest.mark.slow
def test_estimate_resamples_other_rates(make_oscillation):
    online = OnlinePhaseEstimator(untrained(), calibration_samples=100, backend="torch")
    at_100 = make_oscillation(seconds=10, rate=100.0)
    at_200 = make_oscillation(seconds=10, rate=200.0)
    phases = online.estimate(at_200, rate=200.0)
    assert phases.shape == (len(at_200),)
    assert np.isnan(phases[:200]).all() and np.isfinite(phases[240:]).all()
    assert len(online.estimate(at_100, rate=100.0)) == len(at_100)


def test_recording_shorter_than_warmup(make_oscillation):
    online = OnlinePhaseEstimator(untrained(), calibration_samples=200, backend="torch")
    with pytest.raises(PhaseRLError, match="shorter than the warm-up"):
        online.estimate(make_oscillation(seconds=1.5), rate=100.0)


def test_step_checks_shape():
    online = OnlinePhaseEstimator(untrained(), calibration_samples=20, backend="torch")
    online.reset(2)
    with pytest.raises(PhaseRLError, match=r"\[2, 3\]"):
        online.step(np.zeros((3, 3)))


def test_checkpoint_round_trip_and_errors(tmp_path, make_oscillation):
    estimator = untrained()
    path = tmp_path / "estimator.pt"
    estimator.save(path, note="test")
    loaded = TrainedEstimator.load(path)
    positions = torch.from_numpy(make_oscillation(seconds=4)[None])
    torch.testing.assert_close(estimate_offline(loaded, positions, 50)[0], estimate_offline(estimator, positions, 50)[0], equal_nan=True)

    with pytest.raises(CheckpointError, match="not found"):
        TrainedEstimator.load(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        TrainedEstimator.load(tmp_path / "junk.pt")
    payload = torch.load(path, weights_only=False)
    torch.save({**payload, "version": 99}, tmp_path / "v99.pt")
    with pytest.raises(CheckpointError, match="version 99"):
        TrainedEstimator.load(tmp_path / "v99.pt")
    torch.save({**payload, "config": {**payload["config"], "hidden_size": 32}}, tmp_path / "shape.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        TrainedEstimator.load(tmp_path / "shape.pt")
    # a checkpoint of a version with a feature option this one does not have, or a bad value
    features = payload["config"]["features"]
    for name, value, message in (("newer", {**features, "future_option": 1.0}, r"newer\.pt: saved with "
                                  r"model\.features\.future_option, which this version"),
                                 ("bad", {**features, "scale": "log"}, r"bad\.pt: model\.features\.scale")):
        torch.save({**payload, "config": {**payload["config"], "features": value}}, tmp_path / f"{name}.pt")
        with pytest.raises(CheckpointError, match=message):
            TrainedEstimator.load(tmp_path / f"{name}.pt")


def test_checkpoint_from_before_the_hand_over_keeps_its_features(tmp_path, make_oscillation):
    """A checkpoint saved before ``handover_s``, the first-cycle options and the drift gate existed
    was trained on the running mean alone: it loads with them off."""
    estimator = untrained()  # the schema's defaults: the shipped estimator's features
    path = tmp_path / "estimator.pt"
    estimator.save(path)
    payload = torch.load(path, weights_only=False)
    first_cycle = ("handover_s", "half_cycle_centre", "harmonic_centre", "drift_gate")
    features = {k: v for k, v in payload["config"]["features"].items() if k not in first_cycle}
    torch.save({**payload, "config": {**payload["config"], "features": features}}, tmp_path / "old.pt")
    old = TrainedEstimator.load(tmp_path / "old.pt")
    assert (old.config.features.handover_s, old.config.features.half_cycle_centre) == (None, False)
    assert TrainedEstimator.load(path).config.features.handover_s == 20.0
    positions = torch.from_numpy(make_oscillation(seconds=6)[None])
    without = untrained()
    without.config.features = FeatureConfig(handover_s=None, half_cycle_centre=False, harmonic_centre=False, drift_gate=False)
    torch.testing.assert_close(estimate_offline(old, positions, 3)[0], estimate_offline(without, positions, 3)[0], equal_nan=True)
    assert not torch.allclose(estimate_offline(old, positions, 3)[0], estimate_offline(estimator, positions, 3)[0], equal_nan=True)


def test_window_network_as_a_tensordict_module():
    """TorchRL code calls the estimator through keys: features_window -> phase_sincos."""
    from tensordict import TensorDict

    from phase_rl.modules.lstm import as_tensordict_module

    estimator = untrained()
    module = as_tensordict_module(estimator.network)
    windows = torch.randn(4, estimator.config.window, 6)
    td = module(TensorDict({"features_window": windows}, batch_size=[4]))
    with torch.no_grad():
        torch.testing.assert_close(td["phase_sincos"], estimator.network.window_output(windows))


def test_the_compiled_cache_key_follows_the_step_source(tmp_path, monkeypatch):
    """A package compiled from other code of the step (an upgrade, a local edit of the feature
    step) is not reused: the key covers the step's source files, not only the checkpoint."""
    monkeypatch.setenv("PHASE_RL_CACHE", str(tmp_path))
    estimator, cpu = TrainedEstimator.load(), torch.device("cpu")
    assert backends.compiled_cache_path(estimator, cpu) == backends.compiled_cache_path(TrainedEstimator.load(), cpu)
    package = tmp_path / "phase_rl_step_copy"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "features.py").write_text("SCALE = 1.0\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(backends, "STEP_PACKAGES", ("phase_rl_step_copy",))
    paths = []
    for source in ("SCALE = 1.0\n", "SCALE = 2.0\n"):
        (package / "features.py").write_text(source)
        backends.step_source_digest.cache_clear()
        paths.append(backends.compiled_cache_path(estimator, cpu))
    backends.step_source_digest.cache_clear()
    assert paths[0] != paths[1] and paths[0].parent == paths[1].parent == tmp_path / "compiled"
