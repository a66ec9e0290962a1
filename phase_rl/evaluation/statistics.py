"""Intervals of the report (docs/protocol.md): estimator errors clustered by participant."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def cluster_means(values: np.ndarray, clusters: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    """The mean of ``values [N]`` within each cluster (NaN values left out), clusters in first-seen order."""
    names = list(dict.fromkeys(clusters))
    labels = np.array([names.index(c) for c in clusters])
    means = np.array([np.nanmean(values[labels == i]) if np.isfinite(values[labels == i]).any() else np.nan
                      for i in range(len(names))])
    return means, names


def cluster_bootstrap(values: np.ndarray, clusters: Sequence[str], resamples: int = 10_000, seed: int = 0,
                      confidence: float = 0.95) -> dict[str, float]:
    """Mean over clusters of the per-cluster means of ``values [N]``, with its percentile-bootstrap
    interval: ``resamples`` draws of the clusters with replacement (generator seeded ``seed``).

    For a paired comparison pass the per-trajectory differences: the interval is then that of
    the mean per-participant difference. ``significant``: the interval excludes 0.
    """
    means, _ = cluster_means(np.asarray(values, dtype=np.float64), clusters)
    means = means[np.isfinite(means)]
    if len(means) == 0:
        return {"mean": float("nan"), "low": float("nan"), "high": float("nan"), "clusters": 0, "significant": False}
    rng = np.random.default_rng(seed)
    draws = means[rng.integers(0, len(means), size=(resamples, len(means)))].mean(1)
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(draws, [tail, 1.0 - tail])
    return {"mean": float(means.mean()), "low": float(low), "high": float(high), "clusters": int(len(means)),
            "significant": bool(low > 0 or high < 0)}
