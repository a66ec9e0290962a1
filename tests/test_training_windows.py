"""What the estimator is trained on and with: uniform windows, buffer-calibrated copies, the loss."""

import math

import pytest
import torch

from phase_rl.data.trajectory import Trajectory
from phase_rl.data.windows import LabelledBatch
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.step import calibrate
from phase_rl.signal.circular import circular_error
from phase_rl.signal.features import buffer_statistics
from phase_rl.trainers.supervised import (
    CHORD_EPS,
    WindowSet,
    calibrated_copies,
    network_of,
    orientation_free_loss,
    phase_loss,
)


def batch_of(make_oscillation, n=3, seconds=12.0):
    trajectories = [Trajectory(positions=make_oscillation(seconds=seconds + s, seed=s), rate=100.0)
                    for s in range(n)]
    return LabelledBatch.from_trajectories(trajectories)


def test_epoch_draw_is_uniform_windows_without_replacement():
    valid = torch.ones(4, 60, dtype=torch.bool)
    windows = WindowSet(torch.zeros(4, 60, 6), valid, torch.zeros(4, 60), 10)
    assert len(windows) == 4 * 51

    plain = windows.draw(40, torch.Generator().manual_seed(3))
    torch.testing.assert_close(plain, torch.randperm(len(windows), generator=torch.Generator().manual_seed(3))[:40])
    assert len(set(plain.tolist())) == 40


def test_mixed_calibration_adds_a_copy_calibrated_on_its_own_first_buffer(make_oscillation):
    batch = batch_of(make_oscillation)
    whole, (calibrated, rotations, lengths, statistics) = calibrated_copies(batch, "mixed", [20, 50], seed=0)
    assert whole.lengths is None and whole.statistics is None  # the whole-trajectory calibration first
    for i in range(3):
        samples = int(lengths[i])
        assert samples in (20, 50)
        seen = torch.isfinite(calibrated[i]).all(-1).nonzero()[:, 0]
        assert int(seen[0]) == samples - 1  # nothing seen before the buffer is full
        expected, rotation = calibrate(batch.positions[i : i + 1], samples)
        torch.testing.assert_close(rotations[i], rotation[0])
        torch.testing.assert_close(calibrated[i, samples - 1 :], expected[0, samples - 1 :], equal_nan=True)
        torch.testing.assert_close(statistics[i], buffer_statistics(expected[0, :samples]))  # the buffer's own
    again = calibrated_copies(batch, "mixed", [20, 50], seed=0)[1]
    assert torch.equal(again[2], lengths)  # seeded


def fine_tune(tmp_path, *overrides):
    from phase_rl.train import run_stages
    from tests.test_cli import compose_config

    cfg = compose_config("+experiment=ci_smoke", "stages=[estimator]", "progress=false",
                         "trainer.supervised.init_checkpoint=shipped", *overrides)
    run_stages(cfg, tmp_path)
    return TrainedEstimator.load(tmp_path / "checkpoints" / "estimator.pt")


@pytest.mark.slow
def test_fine_tuning_starts_from_the_checkpoint_and_keeps_its_normaliser(tmp_path):
    shipped = TrainedEstimator.load()
    unchanged = fine_tune(tmp_path / "lr0", "trainer.supervised.lr=0")  # Adam with lr 0: the start itself
    for name, weight in shipped.network.state_dict().items():
        torch.testing.assert_close(unchanged.network.state_dict()[name], weight, rtol=0, atol=0)
    assert unchanged.info["fine_tuned_from"] == "shipped" and unchanged.info["parent"] == shipped.info

    tuned = fine_tune(tmp_path / "lr", "trainer.supervised.lr=0.001")
    for key, bound in shipped.normaliser.state_dict().items():  # not refitted on the new data
        assert torch.equal(tuned.normaliser.state_dict()[key], bound)
    moved = [not torch.equal(tuned.network.state_dict()[n], w) for n, w in shipped.network.state_dict().items()]
    assert all(moved)  # every weight was trained from there


@pytest.mark.slow
def test_fine_tuning_may_change_the_features_and_saves_the_runs(tmp_path):
    """The network's shape must be the parent's; its features are the run's, in training and in
    the checkpoint it is served with."""
    shipped = TrainedEstimator.load()
    tuned = fine_tune(tmp_path, "trainer.supervised.lr=0.001", "model.features.handover_s=null",
                      "model.features.half_cycle_centre=false", "model.features.harmonic_centre=false",
                      "model.features.drift_gate=false")
    assert shipped.config.features.handover_s == 20.0 and shipped.config.features.half_cycle_centre is True
    assert tuned.config.features.handover_s is None and tuned.config.features.half_cycle_centre is False
    assert network_of(tuned.config) == network_of(shipped.config)


def test_a_checkpoint_saved_with_the_removed_whole_cycle_centre_loads_where_it_was_off(tmp_path):
    """model.features.whole_cycle_centre was removed: a checkpoint saved with it off (as the
    ones of earlier versions were) loads without it; one saved with it on is refused in one
    line naming the file."""
    import pytest

    from phase_rl.errors import CheckpointError
    from phase_rl.modules.lstm import SHIPPED_CHECKPOINT

    payload = torch.load(SHIPPED_CHECKPOINT, weights_only=False)
    off = {**payload["config"]["features"], "whole_cycle_centre": False}
    torch.save({**payload, "config": {**payload["config"], "features": off}}, tmp_path / "off.pt")
    assert not hasattr(TrainedEstimator.load(tmp_path / "off.pt").config.features, "whole_cycle_centre")
    features = {**payload["config"]["features"], "whole_cycle_centre": True, "handover_s": None}
    torch.save({**payload, "config": {**payload["config"], "features": features}}, tmp_path / "on.pt")
    with pytest.raises(CheckpointError) as error:
        TrainedEstimator.load(tmp_path / "on.pt")
    message = str(error.value)
    assert "\n" not in message and message.startswith(f"{tmp_path / 'on.pt'}: ") and "whole_cycle_centre" in message


def test_model_options_train_the_shipped_and_the_papers_features():
    """The schema's feature defaults, and so model=lstm's, are the shipped estimator's;
    model=paper turns off every option the paper does not have."""
    from dataclasses import asdict

    from omegaconf import OmegaConf

    from phase_rl.modules.lstm import SHIPPED_CHECKPOINT
    from phase_rl.signal.features import FeatureConfig
    from tests.test_cli import compose_config

    saved = dict(torch.load(SHIPPED_CHECKPOINT, weights_only=False)["config"]["features"])
    assert saved.pop("whole_cycle_centre", False) is False  # (removed since; checkpoints of earlier versions saved it off)
    assert asdict(FeatureConfig()) == saved
    assert OmegaConf.to_container(compose_config().model.features) == saved
    paper = OmegaConf.to_container(compose_config("model=paper").model.features)
    assert paper == {**saved, "scale": "none", "handover_s": None, "half_cycle_centre": False, "harmonic_centre": False,
                     "buffer_statistics": False, "drift_gate": False}


def constant_fit(angles: torch.Tensor, kind: str) -> torch.Tensor:
    """The constant (sin, cos) output that minimises ``phase_loss`` over labels at ``angles``."""
    target = torch.stack([torch.sin(angles), torch.cos(angles)], -1)
    output = torch.tensor([0.0, 1.0], requires_grad=True)
    optimiser = torch.optim.Adam([output], lr=0.01)
    for _ in range(2000):
        optimiser.zero_grad()
        phase_loss(output.expand_as(target), target, kind).backward()
        optimiser.step()
    return torch.atan2(*output.detach())


def test_the_training_loss_takes_each_sequence_in_the_orientation_that_fits():
    """A sequence whose labels are the output + pi (features oriented the other way than the
    labels' convention) costs nothing; one that is wrong either way costs its lower loss."""
    phases = torch.linspace(0, 6, 50)
    output = torch.stack([torch.sin(phases), torch.cos(phases)], -1)[None].repeat(2, 1, 1)
    target = output.clone()
    target[0] = -target[0]  # labels + pi
    target[1] = torch.stack([torch.sin(phases + 1.0), torch.cos(phases + 1.0)], -1)
    loss = orientation_free_loss(output, target, "chord")
    assert abs(float(loss) - (CHORD_EPS + 2 * math.sin(0.5)) / 2) < 1e-4
    assert phase_loss(output, target, "chord") > loss + 0.5  # the plain loss charges the reversed one 2


def test_chord_loss_is_the_circular_distance_and_fits_the_median_label():
    """On the unit circle the chord loss is 2|sin(d/2)| (|d| for small errors); fitted to labels
    with a skewed spread, as at a turning point, it lands on their median, and so scores a lower
    mean absolute circular error than the MSE's mean."""
    errors = torch.tensor([0.01, 0.3, 1.0, 3.0])
    target = torch.stack([torch.zeros(4), torch.ones(4)], -1)
    output = torch.stack([torch.sin(errors), torch.cos(errors)], -1)
    for d, one in zip(errors, output):
        torch.testing.assert_close(phase_loss(one[None], target[:1], "chord"), 2 * torch.sin(d / 2), atol=1e-4, rtol=0)

    angles = torch.cat([torch.zeros(60), torch.full((40,), 1.2)])  # median 0, mean ~0.47
    chord, mse = constant_fit(angles, "chord"), constant_fit(angles, "mse")
    assert abs(chord) < 0.05 and mse > 0.4
    score = lambda fit: circular_error(fit.expand_as(angles), angles).mean()
    assert score(chord) < 0.9 * score(mse)  # 0.48 against 0.57


def test_extra_data_joins_each_dataset_split_by_its_own_split():
    from phase_rl.data.dataset import load_dataset, split_dataset
    from phase_rl.trainers.supervised import training_splits
    from tests.test_cli import compose_config

    cfg = compose_config("data=tiny", "+data@trainer.supervised.extra_data.more=tiny",
                         "trainer.supervised.extra_data.more.synthetic.seed=7")
    base = split_dataset(load_dataset(cfg.data), cfg.data.split)
    more = split_dataset(load_dataset(cfg.trainer.supervised.extra_data.more), cfg.data.split)
    joined = training_splits(cfg)
    for name in ("train", "val"):
        assert [t.positions.tobytes() for t in joined[name]] == \
            [t.positions.tobytes() for t in base[name] + more[name]]
    assert not any((a.positions == b.positions).all() for a in base["train"] for b in more["train"]
                   if a.positions.shape == b.positions.shape)  # another seed, other trajectories
    assert len(training_splits(compose_config("data=tiny"))["train"]) == len(base["train"])


def test_a_broken_extra_dataset_is_named_by_its_own_key():
    from phase_rl.errors import PhaseRLError
    from phase_rl.trainers.supervised import training_splits
    from tests.test_cli import compose_config

    cfg = compose_config("data=tiny", "+data@trainer.supervised.extra_data.wide=synthetic_wide",
                         "trainer.supervised.extra_data.wide.synthetic.groups=2")
    with pytest.raises(PhaseRLError, match=r"^trainer\.supervised\.extra_data\.wide\.synthetic\.sinusoidal_groups: "):
        training_splits(cfg)
