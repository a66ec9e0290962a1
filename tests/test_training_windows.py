"""What the estimator is trained on and with: uniform windows, the starts of streams, the loss."""

import numpy as np
import torch

from phase_rl.data.trajectory import Trajectory
from phase_rl.data.windows import LabelledBatch, stream_start_indices, window_indices
from phase_rl.modules.lstm import TrainedEstimator
from phase_rl.serving.step import calibrate
from phase_rl.signal.circular import circular_error
from phase_rl.trainers.supervised import (
    WindowSet,
    network_of,
    phase_loss,
    stream_start_copies,
)


def batch_of(make_oscillation, n=3, seconds=12.0):
    trajectories = [Trajectory(positions=make_oscillation(seconds=seconds + s, seed=s), rate=100.0)
                    for s in range(n)]
    return LabelledBatch.from_trajectories(trajectories)


def test_stream_start_is_the_window_from_the_first_valid_feature():
    valid = torch.zeros(3, 50, dtype=torch.bool)
    valid[0, 5:] = True  # the stream begins at sample 5
    valid[1, 2:] = True
    valid[1, 6] = False  # a gap inside its first window: no start
    valid[2, 40:] = True  # too close to the end for a window of 20
    starts = stream_start_indices(valid, torch.zeros(3, 50), 20)
    assert starts.tolist() == [[0, 24]]
    assert [0, 24] in window_indices(valid, torch.zeros(3, 50), 20).tolist()  # an ordinary window too


def test_epoch_draw_mixes_stream_starts_into_uniform_windows():
    valid = torch.ones(4, 60, dtype=torch.bool)
    windows = WindowSet(torch.zeros(4, 60, 6), valid, torch.zeros(4, 60), 10, pool_rows=2)
    assert len(windows) == 2 * 51 and len(windows.starts) == 4  # the rows past the pool give their start only

    plain = windows.draw(40, 0.0, torch.Generator().manual_seed(3))
    torch.testing.assert_close(plain, torch.randperm(len(windows), generator=torch.Generator().manual_seed(3))[:40])

    mixed = windows.draw(40, 0.25, torch.Generator().manual_seed(3))
    starts = mixed[mixed >= len(windows)]
    assert len(mixed) == 40 and len(starts) == 10
    assert len(set(mixed[mixed < len(windows)].tolist())) == 30  # uniform rows without replacement
    ends = windows._all[starts]
    assert (ends[:, 1] == 9).all()  # each begins at its row's first sample


def test_stream_start_copies_begin_anywhere_calibrated_on_their_own_buffer(make_oscillation):
    batch = batch_of(make_oscillation)
    copies = stream_start_copies(batch, [20, 50], copies=2, span=300, seed=0)
    assert len(copies) == 2
    starts = set()
    for calibrated, rotations, lengths in copies:
        for i in range(3):
            seen = torch.isfinite(calibrated[i]).all(-1).nonzero()[:, 0]
            first, samples = int(seen[0]), int(lengths[i])
            start = first - samples + 1  # where this copy's recording began
            starts.add(start)
            assert samples in (20, 50) and start >= 0
            assert int(batch.lengths[i]) - first >= 300  # a whole training sequence after it
            expected, rotation = calibrate(batch.positions[i : i + 1, start:], samples)
            torch.testing.assert_close(rotations[i], rotation[0])
            torch.testing.assert_close(calibrated[i, first:], expected[0, samples - 1 :], equal_nan=True)
    assert len(starts) > 1  # random places, not the recording's start
    np.testing.assert_array_equal(copies[0][0].isnan().numpy(),
                                  stream_start_copies(batch, [20, 50], 2, 300, 0)[0][0].isnan().numpy())  # seeded


def fine_tune(tmp_path, *overrides):
    from phase_rl.train import run_stages
    from tests.test_cli import compose_config

    cfg = compose_config("+experiment=ci_smoke", "stages=[estimator]", "progress=false",
                         "trainer.supervised.init_checkpoint=shipped", *overrides)
    run_stages(cfg, tmp_path)
    return TrainedEstimator.load(tmp_path / "checkpoints" / "estimator.pt")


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


def test_fine_tuning_may_change_the_features_and_saves_the_runs(tmp_path):
    """The network's shape must be the parent's; its features are the run's, in training and in
    the checkpoint it is served with."""
    shipped = TrainedEstimator.load()
    tuned = fine_tune(tmp_path, "trainer.supervised.lr=0.001", "model.features.whole_cycle_centre=true",
                      "model.features.handover_s=null", "model.features.half_cycle_centre=false",
                      "model.features.harmonic_centre=false")
    assert shipped.config.features.whole_cycle_centre is False
    assert tuned.config.features.whole_cycle_centre is True and tuned.config.features.handover_s is None
    assert network_of(tuned.config) == network_of(shipped.config)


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


def test_stream_start_copies_draw_from_their_own_buffer_lengths(monkeypatch):
    from phase_rl.trainers import supervised
    from tests.test_cli import compose_config

    drawn = []

    def recorded(*args, **kwargs):
        drawn.append(stream_start_copies(*args, **kwargs))
        return drawn[-1]

    monkeypatch.setattr(supervised, "stream_start_copies", recorded)
    common = ("+experiment=ci_smoke", "trainer.supervised.calibration=mixed", "trainer.supervised.stream_start_copies=2")
    supervised.build_window_sets(compose_config(*common, "trainer.supervised.stream_start_buffer_samples=[7]"))
    supervised.build_window_sets(compose_config(*common, "trainer.supervised.buffer_samples=[20,50]"))
    own, default = ([int(n) for _, _, lengths in copies for n in lengths] for copies in drawn)
    assert set(own) == {7}  # their own list, not buffer_samples
    assert set(default) <= {20, 50} and len(default) == len(own)  # unset: buffer_samples


def test_burn_in_starts_each_sequence_from_the_state_it_has_online():
    from phase_rl.trainers.supervised import burn_in_state

    estimator = TrainedEstimator.load()  # a streaming network, in eval mode
    features = torch.randn(2, 80, 6, generator=torch.Generator().manual_seed(0))
    valid = torch.ones(2, 80, dtype=torch.bool)
    valid[1, 30] = False  # a gap: row 1's run of valid features begins again at 31
    features[1, 30] = float("nan")
    windows = WindowSet(features, valid, torch.zeros(2, 80), 20, burn_in=100)
    wanted = [[0, 59], [1, 59], [1, 50]]  # sequences from samples 40, 40 and 31
    rows = torch.tensor([windows._all.tolist().index(w) for w in wanted])
    batch = windows.batch(rows, estimator)
    assert batch.burn.tolist() == [40, 9, 0]  # all of the run before each, none after the gap

    with torch.no_grad():
        output, _ = estimator.network(batch.windows, burn_in_state(estimator.network, batch.prefix, batch.burn))
        stream0, _ = estimator.network(estimator.normalise(features[:1, :60]))  # online, from the run's start
        stream1, _ = estimator.network(estimator.normalise(features[1:, 31:60]))
    torch.testing.assert_close(output[0], stream0[0, 40:])
    torch.testing.assert_close(output[1], stream1[0, 9:])
    torch.testing.assert_close(output[2], stream1[0, :20])  # a run's start: the zero state


def test_burn_in_scores_the_outputs_an_online_stream_emits():
    from phase_rl.trainers.supervised import TrainingBatch, window_loss

    estimator = TrainedEstimator.load()
    windows = torch.randn(2, 30, 6, generator=torch.Generator().manual_seed(1))
    target = torch.nn.functional.normalize(torch.randn(2, 30, 2, generator=torch.Generator().manual_seed(2)), dim=-1)
    prefix = torch.randn(2, 5, 6, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        plain = window_loss(estimator, TrainingBatch(windows, target), "chord")
        unburnt = window_loss(estimator, TrainingBatch(windows, target, prefix, torch.tensor([0, 0])), "chord")
        burnt = window_loss(estimator, TrainingBatch(windows, target, prefix, torch.tensor([5, 0])), "chord")
        state = (torch.zeros(1, 1, 128), torch.zeros(1, 1, 128))
        _, state = estimator.network(prefix[:1], state)
        first, _ = estimator.network(windows[:1], state)
        second, _ = estimator.network(windows[1:])
    torch.testing.assert_close(unburnt, plain)  # no burn-in: the first w outputs of each are left out
    # five samples before it: the first sequence is scored from its 6th output (run of 10), the other from its 11th
    expected = torch.cat([phase_loss(first[0, 5:], target[0, 5:], "chord").expand(25),
                          phase_loss(second[0, 10:], target[1, 10:], "chord").expand(20)]).mean()
    torch.testing.assert_close(burnt, expected)


def test_burn_in_share_leaves_the_other_sequences_to_the_zero_state():
    valid = torch.ones(1, 400, dtype=torch.bool)
    features = torch.randn(1, 400, 6, generator=torch.Generator().manual_seed(4))
    estimator = TrainedEstimator.load()
    shared = WindowSet(features, valid, torch.zeros(1, 400), 20, burn_in=30, burn_in_share=0.5)
    rows = torch.arange(100, len(shared))  # windows from sample 100 on: 30 samples before each
    burn = shared.batch(rows, estimator).burn
    assert set(burn.tolist()) == {0, 30}
    assert 0.4 < (burn == 30).float().mean() < 0.6
    again = WindowSet(features, valid, torch.zeros(1, 400), 20, burn_in=30, burn_in_share=0.5)
    assert torch.equal(again.batch(rows, estimator).burn, burn)  # drawn once, seeded
    everyone = WindowSet(features, valid, torch.zeros(1, 400), 20, burn_in=30)
    assert (everyone.batch(rows, estimator).burn == 30).all()
