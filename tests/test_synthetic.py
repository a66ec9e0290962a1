"""The synthetic protocol dataset (phase_rl.data.synthetic) and the dataset helpers (phase_rl.data.dataset)."""

import itertools
import json
import warnings
from collections import defaultdict
from dataclasses import replace

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from phase_rl.data import dataset as ds
from phase_rl.data import synthetic
from phase_rl.data.config import DataConfig, SplitConfig, SyntheticConfig
from phase_rl.data.trajectory import Trajectory
from phase_rl.errors import PhaseRLError
from phase_rl.signal.labels import phase_labels

torch.set_num_threads(1)

SMALL = SyntheticConfig(groups=2, participants=2, trials=2, duration_s=[20.0, 25.0])


@pytest.fixture(scope="module")
def small():
    return synthetic.generate(SMALL)


@pytest.fixture(scope="module")
def default_data():
    return synthetic.generate(SyntheticConfig())


def _sessions(trajectories):
    sessions = defaultdict(list)
    for t in trajectories:
        sessions[t.group, t.condition, t.trial].append(t)
    return sessions


def _mean_plv(trajectories, condition, key):
    values = []
    for (_, cond, _), members in _sessions(trajectories).items():
        if cond != condition:
            continue
        n = min(len(m) for m in members)
        phases = [key(m)[:n] for m in members]
        for a, b in itertools.combinations(phases, 2):
            values.append(abs(np.exp(1j * (a - b)).mean()))
    return float(np.mean(values))


# ---------------------------------------------------------------------------------------
# Generator.


def test_small_dataset_structure(small):
    assert len(small) == 2 * 2 * 2 * 2
    names = [t.name for t in small]
    assert len(set(names)) == len(names)
    assert {(t.group, t.participant, t.condition, t.trial) for t in small} == set(
        itertools.product([1, 2], [1, 2], ["blinded", "coupled"], [1, 2])
    )
    for t in small:
        assert isinstance(t, Trajectory)
        assert t.source == "synthetic" and t.marker == "finger" and t.rate == 100.0
        assert 20.0 <= t.duration <= 25.0
        latent = t.extra["latent_phase"]
        assert latent.shape == (len(t),)
        assert np.all(np.diff(latent) > 0) and 0 <= latent[0] < 2 * np.pi
        assert 0.2 <= t.extra["frequency_hz"] <= 1.5
        assert 0.05 <= t.extra["amplitude_m"] <= 0.30
        assert t.extra["coupled"] == (t.condition == "coupled")
        json.dumps({k: v for k, v in t.extra.items() if k != "latent_phase"})
    # Participants of one session share its duration.
    for members in _sessions(small).values():
        assert len({len(m) for m in members}) == 1


def _label_agreement(t):
    """(offset, mean residual, advance ratio, backward fraction) of the offline label vs the latent phase."""
    label = phase_labels(torch.from_numpy(t.positions), t.rate).numpy()
    latent = t.extra["latent_phase"]
    diff = np.angle(np.exp(1j * (label - latent)))
    offset = np.angle(np.exp(1j * diff).mean())
    residual = np.abs(np.angle(np.exp(1j * (diff - offset)))).mean()
    unwrapped = np.unwrap(label)
    edge = int(t.rate)  # the label's edge effects: scoring skips the first and last second too
    advance = (unwrapped[-edge] - unwrapped[edge]) / (latent[-edge] - latent[edge])
    step = int(0.25 * t.rate)  # monotonic at the scale of a quarter second (sensor noise aside)
    backward = np.mean(unwrapped[step:] - unwrapped[:-step] <= 0)
    return offset, residual, advance, backward


def _check_labels(trajectories):
    for t in trajectories:
        offset, residual, advance, backward = _label_agreement(t)
        assert abs(offset) < 0.5, t.name  # latent 0 is the maximum along +PC1, as the label's
        assert residual < 0.3, t.name
        assert 0.95 < advance < 1.05, t.name  # ~2 pi per latent cycle
        assert backward < 0.02, t.name


def test_labels_track_the_latent_phase(small):
    _check_labels(small)


def test_same_seed_same_data_other_seed_other_data(small):
    again = synthetic.generate(SMALL)
    for a, b in zip(small, again):
        assert a.name == b.name
        assert np.array_equal(a.positions, b.positions, equal_nan=True)
        assert np.array_equal(a.extra["latent_phase"], b.extra["latent_phase"])
    other = synthetic.generate(replace(SMALL, seed=SMALL.seed + 1))
    assert all(not np.array_equal(a.positions, b.positions, equal_nan=True) for a, b in zip(small, other) if len(a) == len(b))
    assert [len(a) for a in small] != [len(b) for b in other]


@pytest.mark.parametrize("change", [{"trials": 3}, {"groups": 3}, {"conditions": ["blinded"]}])
def test_adding_or_removing_trials_does_not_reshuffle_the_others(small, change):
    other = {t.name: t for t in synthetic.generate(replace(SMALL, **change))}
    common = [t for t in small if t.name in other]
    assert len(common) >= 8
    for t in common:
        assert np.array_equal(t.positions, other[t.name].positions, equal_nan=True), t.name
        assert np.array_equal(t.extra["latent_phase"], other[t.name].extra["latent_phase"]), t.name


def test_coupled_trials_are_phase_locked(small):
    data = synthetic.generate(replace(SMALL, participants=3))
    coupled = _mean_plv(data, "coupled", lambda t: t.extra["latent_phase"])
    blinded = _mean_plv(data, "blinded", lambda t: t.extra["latent_phase"])
    assert coupled > 0.9 and blinded < 0.5 and coupled > blinded + 0.4
    labelled = lambda t: phase_labels(torch.from_numpy(t.positions), t.rate).numpy()  # noqa: E731
    assert _mean_plv(data, "coupled", labelled) > _mean_plv(data, "blinded", labelled) + 0.4
    # Coupled participants share the group's tempo; blinded ones keep their own.
    for (_, cond, _), members in _sessions(data).items():
        f = [m.extra["frequency_hz"] for m in members]
        if cond == "coupled":
            assert max(f) / min(f) < 1.05


def test_gaps_are_nan_rows_of_the_protocol_length():
    data = synthetic.generate(replace(SMALL, gap_trial_fraction=1.0))
    for t in data:
        runs = ds._nan_runs(t.valid)
        assert 1 <= len(runs) <= 4, t.name
        assert all(0.05 <= n / t.rate <= 0.5 for n in runs), t.name
        assert np.isnan(t.positions[~t.valid]).all()  # whole rows
        assert [list(g) for g in t.extra["gaps"]] == [[s, n] for s, n in t.extra["gaps"]]
        assert t.valid[: int(t.rate)].all() and t.valid[-int(t.rate) :].all()
    none = synthetic.generate(replace(SMALL, gap_trial_fraction=0.0))
    assert all(t.valid.all() for t in none)


def test_bad_config_is_a_one_line_error():
    with pytest.raises(PhaseRLError, match="data.synthetic.conditions"):
        synthetic.generate(replace(SMALL, conditions=["blinded", "dancing"]))
    with pytest.raises(PhaseRLError, match="data.synthetic.frequency_hz"):
        synthetic.generate(replace(SMALL, frequency_hz=[1.5, 0.2]))


def test_default_dataset_matches_the_protocol(default_data):
    data = default_data
    assert len(data) == 288
    assert {(t.group, t.participant, t.condition, t.trial) for t in data} == set(
        itertools.product(range(1, 7), range(1, 5), ["blinded", "coupled"], range(1, 7))
    )
    summary = ds.describe(data)
    json.dumps(summary)
    assert summary["trajectories"] == 288 and summary["conditions"] == {"blinded": 144, "coupled": 144}
    assert summary["participants"] == 24
    stats = [ds.measure(t) for t in data]
    frequency = np.array([s["frequency_hz"] for s in stats])
    amplitude = np.array([s["amplitude_m"] for s in stats])
    share = np.array([s["principal_share"] for s in stats])
    offset = np.array([s["offset_m"] for s in stats])
    duration = np.array([s["duration_s"] for s in stats])
    assert 0.2 <= frequency.min() and frequency.max() <= 1.5
    assert frequency.max() / frequency.min() > 3  # spans the range
    assert 0.05 * 0.95 <= amplitude.min() and amplitude.max() <= 0.30 * 1.05
    assert amplitude.max() / amplitude.min() > 3
    assert 0.90 - 0.005 <= share.min() and share.max() <= 0.99
    assert 30.0 <= duration.min() and duration.max() <= 60.0
    assert 0.5 <= offset.min() and offset.max() <= 2.0
    gapped = [s for s in stats if s["gap_s"]]
    assert 0.15 <= len(gapped) / len(stats) <= 0.45  # gap_trial_fraction = 0.3
    assert all(1 <= len(s["gap_s"]) <= 4 and 0.05 <= min(s["gap_s"]) and max(s["gap_s"]) <= 0.5 for s in gapped)
    # Coupled sessions phase-lock; blinded ones do not.
    latent = lambda t: t.extra["latent_phase"]  # noqa: E731
    assert _mean_plv(data, "coupled", latent) > 0.9 > 0.3 > _mean_plv(data, "blinded", latent)
    _check_labels(data)


# ---------------------------------------------------------------------------------------
# Loading and caching.


def _data_cfg(tmp_path, synthetic_cfg=SMALL):
    return DataConfig(source="synthetic", cache_dir=str(tmp_path / "cache"), synthetic=synthetic_cfg)


# Trajectory's dataclass __eq__ compares the positions arrays with ==, which is ambiguous for
# arrays: compare the metadata, then the arrays.
def _meta(t):
    return (t.group, t.participant, t.condition, t.trial, t.source, t.marker, t.rate, len(t))


def _same_data(a, b):
    assert [_meta(t) for t in a] == [_meta(t) for t in b]
    for x, y in zip(a, b):
        assert np.array_equal(x.positions, y.positions, equal_nan=True)
        assert np.array_equal(x.extra["latent_phase"], y.extra["latent_phase"])
        rest = lambda t: {k: v for k, v in t.extra.items() if k != "latent_phase"}  # noqa: E731
        assert rest(x) == rest(y)


def test_cache_is_written_then_read(tmp_path, monkeypatch, small):
    cfg = _data_cfg(tmp_path)
    first = ds.load_dataset(cfg)
    path = ds.cache_path(cfg)
    assert path.is_file() and path.name == f"synthetic-{ds.synthetic_hash(SMALL)}.npz"
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left
    _same_data(first, small)

    def fail(cfg):
        raise AssertionError("generated again instead of reading the cache")

    monkeypatch.setattr(synthetic, "generate", fail)
    _same_data(ds.load_dataset(cfg), small)


def test_corrupt_cache_is_regenerated(tmp_path, small):
    cfg = _data_cfg(tmp_path)
    path = ds.cache_path(cfg)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"PK\x03\x04 not really a zip file")
    with pytest.warns(UserWarning, match="regenerating"):
        data = ds.load_dataset(cfg)
    _same_data(data, small)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _same_data(ds.load_dataset(cfg), small)  # the rewritten file reads cleanly


def test_cache_key_is_stable_and_specific():
    assert ds.synthetic_hash(SMALL) == ds.synthetic_hash(replace(SMALL, duration_s=[20, 25]))
    assert ds.synthetic_hash(SMALL) != ds.synthetic_hash(replace(SMALL, seed=1))
    assert ds.synthetic_hash(SMALL) != ds.synthetic_hash(replace(SMALL, coupling=1.4))
    assert len(ds.synthetic_hash(SMALL)) == 16


def test_load_accepts_omegaconf(tmp_path, small):
    structured = OmegaConf.structured(_data_cfg(tmp_path))
    _same_data(ds.load_dataset(structured), small)
    plain = OmegaConf.create(
        {"source": "synthetic", "cache_dir": str(tmp_path / "other"), "synthetic": {"groups": 2, "participants": 2, "trials": 2, "duration_s": [20, 25]}}
    )
    _same_data(ds.load_dataset(plain), small)
    assert (tmp_path / "other").is_dir()


def test_missing_recording_names_the_key_and_path(tmp_path):
    missing = tmp_path / "nowhere" / "trial.csv"
    with pytest.raises(PhaseRLError, match=r"data\.source.*nowhere"):
        ds.load_dataset(DataConfig(source=str(missing), cache_dir=str(tmp_path)))


def test_recordings_are_read_with_marker_and_unit(tmp_path, monkeypatch):
    from phase_rl.data import recordings

    calls = []
    one = Trajectory(positions=np.zeros((5, 3)), rate=100.0, source="x.csv")

    def read_recording(path, marker=None, unit=None, **kw):
        calls.append(("file", path, marker, unit))
        return one

    def read_folder(path, marker=None, unit=None, **kw):
        calls.append(("folder", path, marker, unit))
        return [one, one]

    monkeypatch.setattr(recordings, "read_recording", read_recording)
    monkeypatch.setattr(recordings, "read_folder", read_folder)
    file = tmp_path / "g1_p1_blinded_t1.csv"
    file.write_text("x,y,z\n")
    loaded = ds.load_dataset(DataConfig(source=str(file), marker="FIN", unit="mm", cache_dir=str(tmp_path)))
    assert len(loaded) == 1 and loaded[0] is one
    assert len(ds.load_dataset(DataConfig(source=str(tmp_path), marker="FIN", cache_dir=str(tmp_path)))) == 2
    assert [c[0] for c in calls] == ["file", "folder"]
    assert calls[0][2:] == ("FIN", "mm") and calls[1][2:] == ("FIN", None)


# ---------------------------------------------------------------------------------------
# Split.


def test_split_rules(small):
    data = synthetic.generate(replace(SMALL, groups=3))
    split = SplitConfig(train_groups=[1, 2], test_groups=[3], val_fraction=0.25, seed=0)
    parts = ds.split_dataset(data, split)
    assert set(parts) == {"train", "val", "test"}
    assert all(t.group in (1, 2) for t in parts["train"] + parts["val"])
    assert all(t.group == 3 for t in parts["test"])
    pool = [t for t in data if t.group in (1, 2)]
    assert len(parts["val"]) == round(0.25 * len(pool)) == 4
    assert sorted(t.name for t in parts["train"] + parts["val"]) == sorted(t.name for t in pool)
    assert not {t.name for t in parts["train"]} & {t.name for t in parts["val"]}
    # Deterministic, independent of the input order; another seed gives another val set.
    again = ds.split_dataset(list(reversed(data)), split)
    assert {t.name for t in again["val"]} == {t.name for t in parts["val"]}
    others = [{t.name for t in ds.split_dataset(data, replace(split, seed=s))["val"]} for s in range(1, 6)]
    assert any(o != {t.name for t in parts["val"]} for o in others)
    # Each list keeps the input order.
    order = {t.name: i for i, t in enumerate(data)}
    for part in parts.values():
        assert [order[t.name] for t in part] == sorted(order[t.name] for t in part)


def test_split_sends_ungrouped_recordings_to_test(small):
    recording = Trajectory(positions=np.zeros((10, 3)), rate=100.0, source="a.c3d", marker="FIN")
    parts = ds.split_dataset(list(small) + [recording], SplitConfig(train_groups=[1], test_groups=[2], val_fraction=0.5))
    assert any(t is recording for t in parts["test"])
    assert not any(t is recording for t in parts["train"] + parts["val"])
    only = ds.split_dataset([recording], SplitConfig())
    assert [t is recording for t in only["test"]] == [True] and only["train"] == [] and only["val"] == []
    # The tiny config's split (conf/data/tiny.yaml) accepted as a DictConfig.
    cfg = OmegaConf.create({"train_groups": [1], "test_groups": [2], "val_fraction": 0.5})
    parts = ds.split_dataset(small, cfg)
    assert len(parts["train"]) == len(parts["val"]) == 4 and len(parts["test"]) == 8


def test_split_rejects_overlapping_groups(small):
    with pytest.raises(PhaseRLError, match="data.split"):
        ds.split_dataset(small, SplitConfig(train_groups=[1, 2], test_groups=[2]))
    with pytest.raises(PhaseRLError, match="val_fraction"):
        ds.split_dataset(small, SplitConfig(val_fraction=1.0))


# ---------------------------------------------------------------------------------------
# Summary and figure.


def test_describe_and_plot(tmp_path, small):
    summary = ds.describe(small)
    json.dumps(summary)
    assert summary["trajectories"] == 16 and summary["conditions"] == {"blinded": 8, "coupled": 8}
    assert summary["groups"] == {"1": 8, "2": 8}
    lo, hi = summary["duration_s"]
    assert 20.0 <= lo <= hi <= 25.0
    assert 0.2 <= summary["frequency_hz"][0] <= summary["frequency_hz"][1] <= 1.5
    path = ds.plot_examples(small, tmp_path / "fig" / "examples.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_default_cache_dir_follows_phase_rl_cache(tmp_path, monkeypatch, small):
    monkeypatch.setenv("PHASE_RL_CACHE", str(tmp_path / "env-cache"))
    cfg = DataConfig(synthetic=SMALL)  # cache_dir is the ${oc.env:PHASE_RL_CACHE,...} interpolation
    assert ds.cache_path(cfg).parent == tmp_path / "env-cache"
    _same_data(ds.load_dataset(cfg), small)
    assert ds.cache_path(cfg).is_file()


def test_adding_groups_keeps_the_split_of_the_existing_groups():
    """A larger training set (data=synthetic_large) never moves a default validation trial."""
    from phase_rl.data.config import SplitConfig, SyntheticConfig
    from phase_rl.data.dataset import split_dataset
    from phase_rl.data.synthetic import generate

    small = generate(SyntheticConfig(groups=3, participants=2, trials=3, duration_s=[20.0, 21.0]))
    large = generate(SyntheticConfig(groups=5, participants=2, trials=3, duration_s=[20.0, 21.0]))
    small_split = split_dataset(small, SplitConfig(train_groups=[1, 2], test_groups=[3]))
    large_split = split_dataset(large, SplitConfig(train_groups=[1, 2, 4, 5], test_groups=[3]))
    for name in ("train", "val", "test"):
        kept = [t.name for t in large_split[name] if t.group in (1, 2, 3)]
        assert kept == [t.name for t in small_split[name]]
    assert any(t.group in (4, 5) for t in large_split["val"])


def test_sinusoidal_groups_move_near_sinusoidally_and_regularly(small):
    """Their waveform departures, period jitter and tempo drift shrink by one factor <= 0.2;
    every other group is bit-identical to the data without them."""
    steady = synthetic.generate(replace(SMALL, sinusoidal_groups=[2]))
    for plain, regular in zip(small, steady):
        if plain.group == 1:
            assert np.array_equal(plain.positions, regular.positions, equal_nan=True)
            continue
        scale = synthetic.SINUSOIDAL_SCALE
        assert regular.extra["period_jitter"] <= scale * plain.extra["period_jitter"] + 1e-12
        assert np.abs(regular.extra["harmonics"]).sum() <= scale * np.abs(plain.extra["harmonics"]).sum() * 1.3 + 1e-3
        tempo = lambda t: np.diff(t.extra["latent_phase"])  # noqa: E731 (phase increments per sample)
        assert np.std(tempo(regular)) < 0.5 * np.std(tempo(plain))


def test_synthetic_xl_extends_synthetic_large():
    """data=synthetic_xl adds groups to data=synthetic_large and changes nothing else: with
    the property above, its groups 1-24, split and test set are those of synthetic_large."""
    from omegaconf import OmegaConf

    from tests.test_cli import compose_config

    large = OmegaConf.to_container(compose_config("data=synthetic_large").data)
    xl = OmegaConf.to_container(compose_config("data=synthetic_xl").data)
    assert xl["synthetic"].pop("groups") > large["synthetic"].pop("groups")
    regular, regular_before = set(xl["synthetic"].pop("sinusoidal_groups")), set(large["synthetic"].pop("sinusoidal_groups"))
    assert regular_before < regular and min(regular - regular_before) > 24
    assert xl["synthetic"] == large["synthetic"]
    assert xl["split"].pop("test_groups") == large["split"].pop("test_groups")
    assert set(large["split"].pop("train_groups")) < set(xl["split"].pop("train_groups"))
    assert xl == large
