"""Marker gaps: the estimator keeps going through any dropout pattern, and recovers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import composed, oscillation
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from phase_rl.evaluation.gaps import evaluate_gaps, span_error
from phase_rl.run import Run
from phase_rl.serving.online import OnlinePhaseEstimator

ESTIMATOR = OnlinePhaseEstimator.from_checkpoint(calibration_samples=100, backend="torch")
POSITIONS = oscillation(seconds=10.0)


@pytest.mark.slow
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.integers(110, 990), st.integers(1, 200)), min_size=1, max_size=6))
def test_no_nan_after_warmup_with_any_gap_pattern(gaps):
    """Gaps (start, length) anywhere after the calibration buffer, up to 2 s, overlapping or not."""
    positions = POSITIONS.copy()
    for start, length in gaps:
        positions[start : start + length] = np.nan
    phases = ESTIMATOR.estimate(positions)
    assert np.isfinite(phases[ESTIMATOR.warmup - 1 :]).all()
    assert np.isnan(phases[: ESTIMATOR.warmup - 1]).all()
    occluded = np.isnan(positions).any(-1)
    assert not ESTIMATOR.measured[occluded].any()  # a gap sample is never reported as measured


def test_span_error_averages_inside_each_span_only():
    error = torch.tensor([[1.0, 2.0, float("nan"), 4.0], [float("nan"), 1.0, 3.0, 5.0]], dtype=torch.float64)
    spans = span_error(error, torch.tensor([0, 1]), torch.tensor([2, 3]))
    torch.testing.assert_close(spans, torch.tensor([1.5, 2.0], dtype=torch.float64))


@pytest.mark.slow
def test_gap_stage_on_tiny_data(tmp_path):
    cfg = composed("+experiment=gap_eval", "data=tiny", "trainer.gaps.gap_s=[0.1,1.0]", "trainer.gaps.calibration_samples=50")
    run = Run(dir=tmp_path)
    evaluate_gaps(cfg, run)
    gaps = run.results["gap_eval"]["gaps"]
    assert set(gaps) == {"0.1", "1"}
    for entry in gaps.values():
        assert entry["nan_after_warmup"] == 0
        assert entry["extrapolated_samples_mean"] >= entry["samples"]  # the gap, then the window refills
    short = gaps["0.1"]
    assert short["after_mean"] <= 2 * short["before_mean"]
    assert gaps["1"]["during_mean"] > short["during_mean"]  # a longer extrapolation drifts further
    assert (tmp_path / "figures" / "gap_eval.png").stat().st_size > 10_000
