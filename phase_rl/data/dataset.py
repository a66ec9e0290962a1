"""The dataset of a run: the cached synthetic protocol or recordings, its split and summary.

* :func:`load_dataset` — ``data.source == "synthetic"``: :func:`phase_rl.data.synthetic.generate`,
  cached in ``data.cache_dir`` (``synthetic-<hash>.npz``, hash of the SyntheticConfig values
  and the generator version; written atomically, a corrupt file is regenerated). Otherwise
  ``data.source`` is a recording file or a folder of them (phase_rl.data.recordings).
* :func:`split_dataset` — train/val by trajectory within ``split.train_groups``, test =
  ``split.test_groups`` and every trajectory without a group (real recordings).
* :func:`measure`, :func:`describe` — statistics measured from the data (not from the
  generator's parameters), for results.json and for the protocol tests.
* :func:`plot_examples` — a PNG of a few trajectories.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import warnings
from collections import Counter
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from phase_rl.data import synthetic
from phase_rl.data.config import DataConfig, SplitConfig, SyntheticConfig
from phase_rl.data.trajectory import Trajectory
from phase_rl.errors import PhaseRLError
from phase_rl.run import atomic_write

CACHE_FORMAT = 1


# ---------------------------------------------------------------------------------------
# Config handling.


def _to_dataclass(cfg: Any, schema: type, key: str):
    """``cfg`` (a dataclass, an OmegaConf DictConfig or a plain dict) as a resolved ``schema`` instance."""
    from omegaconf import DictConfig, OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    try:
        if isinstance(cfg, schema):
            value = OmegaConf.to_object(OmegaConf.structured(cfg))
        elif isinstance(cfg, DictConfig) and OmegaConf.get_type(cfg) is schema:
            value = OmegaConf.to_object(cfg)  # resolved in its own config (interpolations may point anywhere)
        else:
            value = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), cfg))
    except OmegaConfBaseException as exc:
        raise PhaseRLError(f"{key}: {str(exc).splitlines()[0]}") from exc
    if not isinstance(value, schema):
        raise PhaseRLError(f"{key}: expected a {schema.__name__} config, got {type(cfg).__name__}")
    return value


def _plain(value: Any) -> Any:
    """JSON-ready copy with every number as a float (so that 30 and 30.0 hash alike)."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    return str(value)


def synthetic_hash(cfg: SyntheticConfig) -> str:
    """Stable 16-hex-digit hash of the SyntheticConfig values and the generator version."""
    payload = {"generator": synthetic.GENERATOR_VERSION, "format": CACHE_FORMAT, "config": _plain(dataclasses.asdict(cfg))}
    text = json.dumps(payload, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


def cache_path(cfg: DataConfig | Any) -> Path:
    """Where the synthetic dataset of ``cfg`` is cached."""
    data = _to_dataclass(cfg, DataConfig, "data")
    return Path(data.cache_dir).expanduser() / f"synthetic-{synthetic_hash(data.synthetic)}.npz"


# ---------------------------------------------------------------------------------------
# The cache file: one .npz, arrays concatenated along time, metadata as JSON.


def _pack(trajectories: Sequence[Trajectory], key: str) -> dict[str, np.ndarray]:
    meta = []
    for t in trajectories:
        extra = {k: v for k, v in t.extra.items() if k != "latent_phase"}
        meta.append(
            {
                "rate": t.rate,
                "group": t.group,
                "participant": t.participant,
                "condition": t.condition,
                "trial": t.trial,
                "source": t.source,
                "marker": t.marker,
                "extra": extra,
            }
        )
    return {
        "key": np.array(key),
        "lengths": np.array([len(t) for t in trajectories], dtype=np.int64),
        "positions": np.concatenate([t.positions for t in trajectories]) if trajectories else np.zeros((0, 3)),
        "latent_phase": np.concatenate([np.asarray(t.extra["latent_phase"], dtype=np.float64) for t in trajectories])
        if trajectories
        else np.zeros(0),
        "meta": np.array(json.dumps(meta)),
    }


def _unpack(arrays, key: str) -> list[Trajectory]:
    if str(arrays["key"][()]) != key:
        raise ValueError("cache key mismatch")
    lengths = arrays["lengths"]
    positions = arrays["positions"]
    latent = arrays["latent_phase"]
    meta = json.loads(str(arrays["meta"][()]))
    if len(meta) != len(lengths) or lengths.sum() != len(positions) or len(latent) != len(positions):
        raise ValueError("inconsistent cache arrays")
    out = []
    start = 0
    for n, m in zip(lengths.tolist(), meta):
        extra = dict(m["extra"])
        extra["latent_phase"] = latent[start : start + n].copy()
        out.append(
            Trajectory(
                positions=positions[start : start + n].copy(),
                rate=m["rate"],
                group=m["group"],
                participant=m["participant"],
                condition=m["condition"],
                trial=m["trial"],
                source=m["source"],
                marker=m["marker"],
                extra=extra,
            )
        )
        start += n
    return out


def _read_cache(path: Path, key: str) -> list[Trajectory] | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as arrays:
            return _unpack(arrays, key)
    except Exception as exc:  # corrupt, truncated or foreign file: regenerate
        warnings.warn(f"{path}: unreadable synthetic cache ({type(exc).__name__}: {exc}); regenerating", stacklevel=3)
        return None


def _write_cache(path: Path, trajectories: Sequence[Trajectory], key: str) -> None:
    """Atomic (:func:`phase_rl.run.atomic_write`). Failure only warns."""
    arrays = _pack(trajectories, key)
    try:
        atomic_write(path, lambda handle: np.savez(handle, **arrays))
    except OSError as exc:
        warnings.warn(f"{path}: cannot write the synthetic cache ({exc}); continuing without it", stacklevel=3)


def load_synthetic(cfg: SyntheticConfig, cache_dir: str | Path | None) -> list[Trajectory]:
    """The synthetic dataset of ``cfg``, from ``cache_dir`` if cached there (``None``: no cache)."""
    if cache_dir is None:
        return synthetic.generate(cfg)
    key = synthetic_hash(cfg)
    path = Path(cache_dir).expanduser() / f"synthetic-{key}.npz"
    cached = _read_cache(path, key)
    if cached is not None:
        return cached
    trajectories = synthetic.generate(cfg)
    _write_cache(path, trajectories, key)
    return trajectories


def check_dataset(cfg: DataConfig | Any) -> None:
    """The one-line error of a ``data`` config that cannot give a dataset, before any is made."""
    _check_data(_to_dataclass(cfg, DataConfig, "data"))


def _check_data(data: DataConfig) -> None:
    if data.source == "synthetic":
        synthetic.check_config(data.synthetic)
    elif not Path(data.source).expanduser().exists():
        raise PhaseRLError(f"data.source: {Path(data.source).expanduser()} does not exist "
                           "(a recording, a folder of recordings, or 'synthetic')")


@contextmanager
def errors_named(key: str):
    """Errors about a ``data`` config name ``key`` instead (a dataset configured under another key)."""
    try:
        yield
    except PhaseRLError as error:
        text = str(error)
        if key == "data" or not text.startswith(("data.", "data:")):
            raise
        raise PhaseRLError(key + text[len("data"):]) from None


def load_dataset(cfg: DataConfig | Any) -> list[Trajectory]:
    """All trajectories of ``data`` (a DataConfig, or the ``data`` node of a Hydra config)."""
    data = _to_dataclass(cfg, DataConfig, "data")
    _check_data(data)
    if data.source == "synthetic":
        return load_synthetic(data.synthetic, data.cache_dir)
    path = Path(data.source).expanduser()
    from phase_rl.data import recordings

    if path.is_dir():
        return list(recordings.read_folder(path, marker=data.marker, unit=data.unit))
    result = recordings.read_recording(path, marker=data.marker, unit=data.unit)
    return [result] if isinstance(result, Trajectory) else list(result)


# ---------------------------------------------------------------------------------------
# Split.


def _sort_key(t: Trajectory) -> tuple:
    return (
        t.group if t.group is not None else -1,
        t.participant if t.participant is not None else -1,
        t.condition or "",
        t.trial if t.trial is not None else -1,
        t.source,
        t.marker,
    )


def split_dataset(trajectories: Sequence[Trajectory], split: SplitConfig | Any) -> dict[str, list[Trajectory]]:
    """``{"train", "val", "test"}`` lists.

    Within each group of ``split.train_groups`` the trajectories are shuffled (by trajectory,
    seeded by ``split.seed`` and the group, in a canonical order so that the input order does
    not matter) and ``round(val_fraction * n)`` of them (at least 1 and at most n - 1 when
    ``0 < val_fraction`` and n >= 2) go to val, the rest to train. Splitting group by group
    keeps a group's split unchanged when other groups are added (a larger training set never
    leaks a validation trajectory of the default one). ``split.test_groups`` and every
    trajectory with ``group=None`` (real recordings) go to test. Trajectories of other groups
    are left out. Each list keeps the input order.
    """
    cfg = _to_dataclass(split, SplitConfig, "data.split")
    train_groups, test_groups = set(cfg.train_groups), set(cfg.test_groups)
    both = sorted(train_groups & test_groups)
    if both:
        raise PhaseRLError(f"data.split: groups {both} are in both train_groups and test_groups")
    if not 0.0 <= cfg.val_fraction < 1.0:
        raise PhaseRLError(f"data.split.val_fraction: must be in [0, 1), got {cfg.val_fraction}")
    pool = [i for i, t in enumerate(trajectories) if t.group is not None and t.group in train_groups]
    test = [i for i, t in enumerate(trajectories) if t.group is None or t.group in test_groups]
    val: set[int] = set()
    for group in sorted({trajectories[i].group for i in pool}):
        members = sorted((i for i in pool if trajectories[i].group == group), key=lambda i: _sort_key(trajectories[i]))
        n = len(members)
        n_val = int(round(cfg.val_fraction * n))
        if cfg.val_fraction > 0 and n >= 2:
            n_val = min(max(n_val, 1), n - 1)
        order = np.random.default_rng([cfg.seed, int(group)]).permutation(n)
        val.update(members[i] for i in order[:n_val])
    return {
        "train": [trajectories[i] for i in pool if i not in val],
        "val": [trajectories[i] for i in pool if i in val],
        "test": [trajectories[i] for i in test],
    }


# ---------------------------------------------------------------------------------------
# Measured statistics.


def _nan_runs(valid: np.ndarray) -> list[int]:
    """Lengths (samples) of the runs of invalid samples."""
    bad = np.concatenate([[False], ~valid, [False]]).astype(np.int8)
    edges = np.diff(bad)
    return (np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).tolist()


def measure(trajectory: Trajectory) -> dict[str, Any]:
    """Statistics of one trajectory measured from its positions.

    frequency_hz: slope of the unwrapped offline label (phase_rl.signal.labels) / 2 pi;
    amplitude_m: median over the label's cycles of half the peak-to-peak PC1 projection;
    principal_share: PC1's share of the variance; offset_m: distance of the mean position
    from the origin; gap_s: lengths of the occlusions (NaN runs).
    """
    import torch

    from phase_rl.signal.calibration import masked_mean_cov, principal_direction
    from phase_rl.signal.labels import hilbert_phase, project_on_pc1

    t = trajectory
    valid = t.valid
    gaps = [n / t.rate for n in _nan_runs(valid)]
    out: dict[str, Any] = {
        "samples": len(t),
        "duration_s": t.duration,
        "missing_fraction": float((~valid).mean()) if len(t) else 0.0,
        "gap_s": gaps,
    }
    if valid.sum() < 3:
        out.update(frequency_hz=math.nan, amplitude_m=math.nan, principal_share=math.nan, offset_m=math.nan)
        return out
    positions = torch.from_numpy(t.positions)
    _, cov = masked_mean_cov(positions)
    _, share = principal_direction(cov)
    projection = project_on_pc1(positions)
    phase = np.unwrap(hilbert_phase(projection, t.rate).numpy())
    times = t.times
    frequency = float(np.polyfit(times, phase, 1)[0] / (2 * math.pi))
    values = projection.numpy()
    cycle = np.floor(np.maximum.accumulate(phase) / (2 * math.pi))  # running max: noise cannot re-cross
    starts = np.flatnonzero(np.diff(cycle) > 0) + 1
    if len(starts) >= 2:
        high = np.fmax.reduceat(values, starts)[:-1]
        low = np.fmin.reduceat(values, starts)[:-1]
        amplitude = float(np.nanmedian(0.5 * (high - low)))
    else:
        amplitude = 0.5 * float(np.nanmax(values) - np.nanmin(values))
    out.update(
        frequency_hz=frequency,
        amplitude_m=amplitude,
        principal_share=float(share),
        offset_m=float(np.linalg.norm(np.nanmean(t.positions, axis=0))),
    )
    return out


def _range(values: Sequence[float]) -> list[float] | None:
    finite = [float(v) for v in values if v is not None and math.isfinite(v)]
    return [min(finite), max(finite)] if finite else None


def describe(trajectories: Sequence[Trajectory]) -> dict[str, Any]:
    """Summary of a dataset (JSON-ready): counts, and ranges measured with :func:`measure`."""
    stats = [measure(t) for t in trajectories]
    gaps = [g for s in stats for g in s["gap_s"]]
    total = sum(s["samples"] for s in stats)
    missing = sum(s["missing_fraction"] * s["samples"] for s in stats)
    return {
        "trajectories": len(trajectories),
        "conditions": dict(sorted(Counter(t.condition or "unknown" for t in trajectories).items())),
        "groups": {str(k): v for k, v in sorted(Counter(t.group for t in trajectories if t.group is not None).items())},
        "ungrouped": sum(t.group is None for t in trajectories),
        "participants": len({(t.group, t.participant) for t in trajectories if t.participant is not None}),
        "sources": dict(sorted(Counter("synthetic" if t.source == "synthetic" else "recording" for t in trajectories).items())),
        "rate_hz": _range([t.rate for t in trajectories]),
        "duration_s": _range([s["duration_s"] for s in stats]),
        "total_duration_s": float(sum(s["duration_s"] for s in stats)),
        "frequency_hz": _range([s["frequency_hz"] for s in stats]),
        "amplitude_m": _range([s["amplitude_m"] for s in stats]),
        "principal_share": _range([s["principal_share"] for s in stats]),
        "offset_m": _range([s["offset_m"] for s in stats]),
        "gap_trajectory_fraction": float(np.mean([bool(s["gap_s"]) for s in stats])) if stats else 0.0,
        "gaps": len(gaps),
        "gap_s": _range(gaps),
        "missing_sample_fraction": float(missing / total) if total else 0.0,
    }


# ---------------------------------------------------------------------------------------
# Figure.


def plot_examples(trajectories: Sequence[Trajectory], path: str | Path, count: int = 4, seconds: float = 10.0) -> Path:
    """PNG of ``count`` trajectories (evenly spread over the list): the 3-D path over the first
    ``seconds``, its PC1 projection, and the offline label phase (and the latent phase, dashed,
    for synthetic ones)."""
    import torch
    from matplotlib.figure import Figure

    from phase_rl.signal.labels import hilbert_phase, project_on_pc1

    path = Path(path)
    chosen = [trajectories[int(i)] for i in np.unique(np.linspace(0, len(trajectories) - 1, min(count, len(trajectories))).round())] if trajectories else []
    rows = max(len(chosen), 1)
    fig = Figure(figsize=(13, 2.8 * rows), layout="constrained")
    for r, t in enumerate(chosen):
        n = min(len(t), int(round(seconds * t.rate)))
        positions = torch.from_numpy(t.positions)
        projection = project_on_pc1(positions)
        label = hilbert_phase(projection, t.rate).numpy()[:n]
        times = t.times[:n]
        shown = (t.positions[:n] - np.nanmean(t.positions, axis=0)) * 1000.0
        ax = fig.add_subplot(rows, 3, 3 * r + 1, projection="3d")
        ax.plot(shown[:, 0], shown[:, 1], shown[:, 2], lw=0.8)
        span = np.nan_to_num(np.nanmax(shown, axis=0) - np.nanmin(shown, axis=0)) if n else np.ones(3)
        ax.set_box_aspect(np.maximum(span, 0.05 * max(float(span.max()), 1e-9)))
        ax.set_title(f"{t.name} — 3-D path, first {times[-1] if n else 0:.0f} s (mm)", fontsize=8)
        ax.tick_params(labelsize=6)
        ax = fig.add_subplot(rows, 3, 3 * r + 2)
        ax.plot(times, projection.numpy()[:n] * 1000.0, lw=0.8)
        ax.set_ylabel("PC1 (mm)", fontsize=8)
        ax.set_xlabel("time (s)", fontsize=8)
        ax = fig.add_subplot(rows, 3, 3 * r + 3)
        ax.plot(times, label, lw=0.8, label="label (PCA + Hilbert)")
        if "latent_phase" in t.extra:
            latent = np.angle(np.exp(1j * np.asarray(t.extra["latent_phase"][:n])))
            ax.plot(times, latent, lw=0.8, ls="--", label="latent")
        ax.set_ylim(-math.pi - 0.2, math.pi + 0.2)
        ax.set_ylabel("phase (rad)", fontsize=8)
        ax.set_xlabel("time (s)", fontsize=8)
        ax.legend(fontsize=6, loc="upper right")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    return path
