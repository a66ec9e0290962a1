"""The wide-motion nuisances of the synthetic generator (phase_rl.data.synthetic) and the condition
tags of both generators: each nuisance does what it says, in the recorded positions."""

from dataclasses import replace

import numpy as np
import pytest

from phase_rl.data import out_of_family, synthetic
from phase_rl.data.config import OutOfFamilyConfig, SyntheticConfig
from phase_rl.errors import PhaseRLError

SMALL = SyntheticConfig(groups=2, participants=2, trials=2, duration_s=[15.0, 20.0])
ALL_ON = {"turn_dwell_probability": 1.0, "stop_probability": 1.0, "speed_change_probability": 1.0,
          "diagonal_probability": 1.0}
# clean movements, so that a nuisance's effect can be read off the positions: no centre drift,
# no cycle-to-cycle amplitude or period changes, little noise
CLEAN = SyntheticConfig(groups=1, participants=4, trials=1, conditions=["blinded"], duration_s=[40.0, 40.0],
                        frequency_hz=[0.3, 1.2], frequency_drift=0.0, period_jitter=[0.0, 0.0], amplitude_m=[0.1, 0.1],
                        amplitude_jitter=0.0, noise_m=[0.0002, 0.0002], centre_drift_m=[0.0, 0.0],
                        gap_trial_fraction=0.0)
NUISANCE_TAGS = ("turn_dwell_s", "stops", "speed_change", "speed_change_samples", "diagonal", "diagonal_axes")


def _along_axis(trajectory):
    """The positions projected on the trajectory's principal axis, centred ``[T]``."""
    centred = trajectory.positions - np.nanmean(trajectory.positions, 0)
    return centred @ np.asarray(trajectory.extra["axis"])


def _along_axis_ood(trajectory):
    centred = trajectory.positions - trajectory.positions.mean(0)
    return centred @ np.asarray(trajectory.extra["axis"])


def test_the_new_fields_at_their_defaults_leave_the_dataset_as_without_the_new_code(monkeypatch):
    with_code = synthetic.generate(SMALL)
    monkeypatch.setattr(synthetic, "_moved", lambda phase, motion, shape, rate: (phase, {}))
    monkeypatch.setattr(synthetic, "_aligned", lambda *args: pytest.fail("a diagonal axis with the nuisances off"))
    without = synthetic.generate(SMALL)
    for a, b in zip(with_code, without, strict=True):
        assert np.array_equal(a.positions, b.positions, equal_nan=True)
        assert np.array_equal(a.extra["latent_phase"], b.extra["latent_phase"])
    neutral = with_code[0].extra
    assert (neutral["turn_dwell_s"], neutral["stops"], neutral["speed_change"], neutral["diagonal"]) == (0.0, [], 1.0, False)


def test_the_nuisances_leave_every_other_draw_unchanged():
    plain, wide = synthetic.generate(SMALL), synthetic.generate(replace(SMALL, **ALL_ON))
    for a, b in zip(plain, wide, strict=True):
        assert not np.array_equal(a.positions, b.positions, equal_nan=True)
        for key in ("amplitude_m", "noise_m", "offset_m", "harmonics", "period_jitter", "stroke_asymmetry", "gaps"):
            assert a.extra[key] == b.extra[key], key


def test_a_stop_is_a_still_stretch_of_the_recorded_positions():
    for trajectory in synthetic.generate(replace(CLEAN, stop_probability=1.0, stop_s=[3.0, 3.0])):
        (start, length), = trajectory.extra["stops"]
        assert length == 301  # 3 s held after the stop's first sample
        x = _along_axis(trajectory)
        still = np.ptp(x[start : start + length])
        assert np.ptp(trajectory.extra["latent_phase"][start : start + length]) == 0.0
        assert still < 0.01 * 2 * 0.1  # noise only: under 1 % of the 200 mm stroke
        moving = [np.ptp(x[s : s + length]) for s in range(0, start - length, length)]
        assert min(moving) > 0.5 * 2 * 0.1  # 3 s of movement span most of a stroke


def test_a_dwell_holds_the_hand_at_every_turning_point():
    for trajectory in synthetic.generate(replace(CLEAN, turn_dwell_probability=1.0, turn_dwell_s=[0.5, 0.5])):
        phase = trajectory.extra["latent_phase"]
        held = np.diff(phase) == 0.0
        edges = np.flatnonzero(np.diff(np.concatenate([[0], held.astype(int), [0]])))
        runs = edges[1::2] - edges[::2]
        cycles = (phase[-1] - phase[0]) / (2 * np.pi)
        assert abs(len(runs) - 2 * cycles) <= 2  # one at each turning point
        assert np.all((runs[:-1] >= 0.8 * 50 - 1) & (runs[:-1] <= 1.2 * 50 + 1))  # 0.5 s +- 20 % (the last may be cut)
        x = _along_axis(trajectory)
        at_holds = np.concatenate([x[s : e + 1] for s, e in zip(edges[::2], edges[1::2])])
        mid, half = (np.nanmax(x) + np.nanmin(x)) / 2, np.ptp(x) / 2
        assert np.all(np.abs(at_holds - mid) > 0.9 * half)  # at the turning points
        assert 0.4 <= trajectory.extra["turn_dwell_s"] <= 0.6


def test_a_diagonal_axis_has_lab_components_of_similar_size():
    trajectories = synthetic.generate(replace(CLEAN, participants=8, diagonal_probability=1.0))
    for trajectory in trajectories:
        x = trajectory.positions - trajectory.positions.mean(0)
        pc1 = np.abs(np.linalg.eigh(x.T @ x)[1][:, -1])
        named = ["xyz".index(a) for a in trajectory.extra["diagonal_axes"]]
        others = [i for i in range(3) if i not in named]
        assert trajectory.extra["diagonal"] and np.all(pc1[named] > 0.4) and np.all(pc1[others] < 0.2)
        assert pc1[named].min() / pc1[named].max() > 0.65  # 45 deg +- a few
    assert {"xyz"} < {t.extra["diagonal_axes"] for t in trajectories}  # body diagonals and two-axis ones


def test_a_speed_change_changes_the_tempo_by_its_factor():
    trajectories = synthetic.generate(replace(CLEAN, participants=8, frequency_hz=[0.2, 1.5], speed_change_probability=1.0))
    for trajectory in trajectories:
        factor, (start, length) = trajectory.extra["speed_change"], trajectory.extra["speed_change_samples"]
        assert 0.6 <= factor <= 1.6 and abs(np.log(factor)) >= np.log(1.2) - 1e-9
        rate = np.diff(trajectory.extra["latent_phase"])
        before, after = rate[max(start - 300, 0) : start].mean(), rate[start + length : start + length + 300].mean()
        assert after / before == pytest.approx(factor, rel=0.02)


@pytest.mark.parametrize("half_range_m, pp_mm", [(0.01, 20.0), (0.225, 450.0)])
def test_the_amplitude_range_reaches_finger_and_arm_size(half_range_m, pp_mm):
    for trajectory in synthetic.generate(replace(CLEAN, participants=2, amplitude_m=[half_range_m, half_range_m])):
        x = _along_axis(trajectory)
        cycle = np.floor(trajectory.extra["latent_phase"] / (2 * np.pi))
        spans = [np.ptp(x[cycle == c]) for c in np.unique(cycle)[1:-1]]
        assert trajectory.extra["amplitude_mm_pp"] == pytest.approx(pp_mm, rel=0.06)
        assert 1000 * np.median(spans) == pytest.approx(trajectory.extra["amplitude_mm_pp"], rel=0.03)


def test_the_tags_follow_the_probabilities_and_bad_values_are_refused():
    trajectories = synthetic.generate(replace(SMALL, participants=4, turn_dwell_probability=0.5, diagonal_probability=0.5))
    assert {t.extra["diagonal"] for t in trajectories} == {True, False}
    assert {t.extra["turn_dwell_s"] > 0 for t in trajectories} == {True, False}
    assert all(not t.extra["stops"] and t.extra["speed_change"] == 1.0 for t in trajectories)
    with pytest.raises(PhaseRLError, match="data.synthetic.stop_probability"):
        synthetic.generate(replace(SMALL, stop_probability=1.5))
    with pytest.raises(PhaseRLError, match="data.synthetic.speed_change"):
        synthetic.generate(replace(SMALL, speed_change=[0.0, 1.2]))


def test_the_out_of_family_tags_change_no_position(monkeypatch):
    cfg = OutOfFamilyConfig(participants=3, trials=2, duration_s=20.0)
    tagged = out_of_family.generate_out_of_family(cfg)
    monkeypatch.setattr(out_of_family, "_condition_tags", lambda segments, duration_s: {})
    untagged = out_of_family.generate_out_of_family(cfg)
    assert all(np.array_equal(a.positions, b.positions) for a, b in zip(tagged, untagged, strict=True))
    assert all(abs(t.extra["amplitude_mm_pp"] - 2000 * t.extra["amplitude_m"]) < 1e-9 for t in tagged)


def test_the_out_of_family_tags_count_the_hesitations_and_measure_the_dwell():
    never = out_of_family.generate_out_of_family(OutOfFamilyConfig(participants=2, trials=1, duration_s=20.0,
                                                                   hesitation_probability=0.0, dwell_s=[0.3, 0.3]))
    always = out_of_family.generate_out_of_family(OutOfFamilyConfig(participants=2, trials=1, duration_s=20.0,
                                                                    hesitation_probability=1.0, hesitation_s=[0.3, 0.3],
                                                                    noise_m=[0.0, 0.0]))
    assert all(t.extra["hesitations"] == 0 and 0.2 < t.extra["turn_dwell_s"] < 0.45 for t in never)
    for trajectory in always:  # the pauses away from the turning points, counted in the positions
        speed = np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=1)
        x = np.abs(_along_axis_ood(trajectory))
        still = (speed < 0.02 * speed.max()) & (x[1:] < 0.47 * x.max())  # hesitations: 0.3-0.7 of the way
        edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(int), [0]])))
        pauses = int(((edges[1::2] - edges[::2]) >= 20).sum())
        assert abs(trajectory.extra["hesitations"] - pauses) <= 1 and pauses > 10
