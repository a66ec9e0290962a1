"""Tests of the signal maths: calibration, offline labels, circular metrics, features.

Everything here calls the project's one implementation of each computation
(``phase_rl.signal``); the tests only build inputs and check properties.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from phase_rl.errors import PhaseRLError
from phase_rl.signal import features as features_module
from phase_rl.signal.calibration import (
    Calibration,
    masked_mean_cov,
    principal_direction,
    rotation_onto_x,
)
from phase_rl.signal.circular import (
    circular_error,
    order_parameter,
    per_trajectory_error,
    set_summary,
    wrap,
)
from phase_rl.signal.features import (
    FeatureConfig,
    FeatureState,
    drift_gate,
    feature_step,
    features_offline,
    running_centre,
)
from phase_rl.signal.labels import phase_labels

torch.set_num_threads(1)

E_X = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
RATE = 100.0

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vectors = st.tuples(finite, finite, finite).map(lambda v: torch.tensor(v, dtype=torch.float64)).filter(
    lambda v: v.norm() > 1e-3
)


def assert_rotation(R: torch.Tensor, atol: float = 1e-12) -> None:
    """R [..., 3, 3] is orthonormal with det +1."""
    eye = torch.eye(3, dtype=R.dtype).expand(R.shape)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=atol, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=R.dtype), atol=atol, rtol=0)


def anisotropic_cloud(direction: torch.Tensor, seed: int, n: int = 400, ratio: float = 3.0) -> torch.Tensor:
    """``[n, 3]`` points with PC1 along ``direction`` (std ratio >= ``ratio`` to the other axes) + offset."""
    rng = np.random.default_rng(seed)
    helper = torch.from_numpy(rng.normal(size=(3, 2)))
    frame, _ = torch.linalg.qr(torch.cat([direction.unsqueeze(-1), helper], -1))  # frame[:, 0] = ±direction
    stds = np.array([1.0, rng.uniform(0.05, 1.0 / ratio), rng.uniform(0.01, 1.0 / ratio)])
    # Exact second moments in the frame: whiten a Gaussian sample, then scale.
    z = rng.normal(size=(n, 3))
    z = z - z.mean(0)
    z = z @ np.linalg.inv(np.linalg.cholesky(np.cov(z.T, bias=True)).T)
    local = torch.from_numpy(z * stds)
    offset = torch.from_numpy(rng.uniform(-2.0, 2.0, size=3))
    return local @ frame.T + offset


# --------------------------------------------------------------------------- calibration


class TestRotationOntoX:
    @given(vectors)
    @settings(max_examples=200, deadline=None)
    def test_maps_direction_onto_x(self, p):
        R = rotation_onto_x(p)
        assert_rotation(R)
        # Within 1e-8 rad of +-x the identity / half-turn is used: a residual of at most ~1.5e-8.
        torch.testing.assert_close(R @ (p / p.norm()), E_X, atol=2e-8, rtol=0)
        if (p[1:] / p.norm()).norm() > 1e-6:
            torch.testing.assert_close(R @ (p / p.norm()), E_X, atol=1e-12, rtol=0)

    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
    @pytest.mark.parametrize("sign", [1.0, -1.0])
    @pytest.mark.parametrize("noise", [0.0, 1e-12, 1e-10, 1e-8, 1e-6, 1e-3])
    def test_parallel_and_antiparallel(self, sign, noise, dtype):
        """p = ±e_x exactly and nearly: the degenerate branches (identity, half-turn) and the
        general formula just above its threshold all give a proper rotation taking p to +x."""
        p = torch.tensor([sign, 0.0, 0.0], dtype=torch.float64)
        p = (p + noise * torch.tensor([0.3, -0.7, 0.6], dtype=torch.float64)).to(dtype)
        R = rotation_onto_x(p)
        tol = 1e-12 if dtype == torch.float64 else 1e-6
        assert_rotation(R, atol=tol)
        # Degenerate branches ignore a residual below ~1e-8, so R p is off by O(noise) there.
        torch.testing.assert_close(R @ (p / p.norm()), E_X.to(dtype), atol=max(tol, 3 * noise), rtol=0)
        if noise == 0.0 and sign > 0:
            torch.testing.assert_close(R, torch.eye(3, dtype=dtype))

    def test_exact_minus_x_is_a_half_turn(self):
        R = rotation_onto_x(-E_X)
        assert_rotation(R)
        torch.testing.assert_close(R @ -E_X, E_X)
        torch.testing.assert_close(R @ R, torch.eye(3, dtype=torch.float64), atol=1e-15, rtol=0)

    def test_batched(self):
        g = torch.Generator().manual_seed(0)
        p = torch.randn(4, 5, 3, generator=g, dtype=torch.float64)
        p[0, 0] = -E_X
        p[0, 1] = E_X
        p[0, 2] = -E_X + 1e-10 * torch.randn(3, generator=g, dtype=torch.float64)
        R = rotation_onto_x(p)
        assert R.shape == (4, 5, 3, 3)
        assert_rotation(R)
        mapped = (R @ (p / p.norm(dim=-1, keepdim=True)).unsqueeze(-1)).squeeze(-1)
        torch.testing.assert_close(mapped, E_X.expand(4, 5, 3), atol=1e-9, rtol=0)
        for i in range(4):
            for j in range(5):
                torch.testing.assert_close(R[i, j], rotation_onto_x(p[i, j]))


class TestCalibrationFit:
    @given(vectors, st.integers(0, 2**31 - 1))
    @settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    def test_pc1_onto_plus_x(self, direction, seed):
        direction = direction / direction.norm()
        points = anisotropic_cloud(direction, seed)
        cal = Calibration.fit(points)
        assert_rotation(cal.rotation)
        torch.testing.assert_close(cal.centre, points.mean(0), atol=1e-12, rtol=0)
        # The first row of R is the PC1 that is sent onto +x; it is ±direction ...
        pc1 = cal.rotation[0]
        assert abs(float(pc1 @ direction)) == pytest.approx(1.0, abs=1e-9)
        # ... oriented by the documented convention: its largest-magnitude component is positive.
        assert pc1[pc1.abs().argmax()] > 0
        # Calibrated cloud: centred, PC1 = +x, so x decorrelated from y, z and of the largest variance.
        calibrated = cal.apply(points)
        mean, cov = masked_mean_cov(calibrated)
        torch.testing.assert_close(mean, torch.zeros(3, dtype=torch.float64), atol=1e-12, rtol=0)
        # (Tolerance 3e-8: within 1e-8 rad of +x rotation_onto_x returns the identity.)
        torch.testing.assert_close(cov[0, 1:], torch.zeros(2, dtype=torch.float64), atol=3e-8, rtol=0)
        assert cov[0, 0] > cov[1, 1] and cov[0, 0] > cov[2, 2]
        direction_after, share = principal_direction(cov)
        torch.testing.assert_close(direction_after, E_X, atol=3e-8, rtol=0)
        assert 0.0 < float(share) <= 1.0
        torch.testing.assert_close(cal.variance_share, share)

    def test_cloud_along_minus_x(self):
        """PCA has no sign: a cloud generated along -e_x has oriented PC1 +e_x (largest component
        positive), so the half-turn branch of rotation_onto_x is never reached from a fit, and
        the rotation is the identity."""
        points = anisotropic_cloud(-E_X, seed=3)
        cal = Calibration.fit(points)
        assert_rotation(cal.rotation)
        torch.testing.assert_close(cal.rotation, torch.eye(3, dtype=torch.float64), atol=1e-9, rtol=0)

    def test_batched_shapes_and_single_sample_apply(self):
        g = torch.Generator().manual_seed(1)
        positions = torch.randn(2, 3, 50, 3, generator=g, dtype=torch.float64) * torch.tensor(
            [3.0, 1.0, 0.2], dtype=torch.float64
        )
        cal = Calibration.fit(positions)
        assert cal.centre.shape == (2, 3, 3)
        assert cal.rotation.shape == (2, 3, 3, 3)
        assert cal.variance_share.shape == (2, 3)
        assert_rotation(cal.rotation)
        whole = cal.apply(positions)
        assert whole.shape == positions.shape
        for t in (0, 17, 49):
            torch.testing.assert_close(cal.apply(positions[..., t, :]), whole[..., t, :])
        single = Calibration.fit(positions[1, 2])
        torch.testing.assert_close(single.rotation, cal.rotation[1, 2])
        torch.testing.assert_close(single.apply(positions[1, 2]), whole[1, 2])

    def test_buffer_uses_only_first_samples(self):
        g = torch.Generator().manual_seed(2)
        positions = torch.randn(4, 300, 3, generator=g, dtype=torch.float64) * torch.tensor(
            [2.0, 0.5, 0.1], dtype=torch.float64
        )
        buffer = 120
        cal = Calibration.fit(positions, samples=buffer)
        reference = Calibration.fit(positions[:, :buffer])
        changed = positions.clone()
        changed[:, buffer:] = 1e3 * torch.randn(4, 300 - buffer, 3, generator=g, dtype=torch.float64)
        changed[:, buffer + 5] = float("nan")
        other = Calibration.fit(changed, samples=buffer)
        for c in (reference, other):
            torch.testing.assert_close(cal.centre, c.centre, rtol=0, atol=0)
            torch.testing.assert_close(cal.rotation, c.rotation, rtol=0, atol=0)
            torch.testing.assert_close(cal.variance_share, c.variance_share, rtol=0, atol=0)

    def test_nan_samples_are_ignored(self):
        g = torch.Generator().manual_seed(3)
        positions = torch.randn(200, 3, generator=g, dtype=torch.float64) * torch.tensor(
            [2.0, 0.5, 0.1], dtype=torch.float64
        ) + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
        occluded = positions.clone()
        gone = torch.zeros(200, dtype=torch.bool)
        gone[[3, 50, 51, 52, 199]] = True
        occluded[gone] = float("nan")
        occluded[10, 1] = float("nan")  # one coordinate missing occludes the whole sample
        gone[10] = True
        cal = Calibration.fit(occluded)
        reference = Calibration.fit(positions[~gone])
        torch.testing.assert_close(cal.centre, reference.centre)
        torch.testing.assert_close(cal.rotation, reference.rotation)
        assert torch.isfinite(cal.rotation).all()
        applied = cal.apply(occluded)
        assert torch.isnan(applied[gone]).all() and torch.isfinite(applied[~gone]).all()
        # With a buffer: NaNs inside the buffer are ignored too.
        cal_buffer = Calibration.fit(occluded, samples=100)
        reference_buffer = Calibration.fit(positions[:100][~gone[:100]])
        torch.testing.assert_close(cal_buffer.rotation, reference_buffer.rotation)


# --------------------------------------------------------------------------- labels


def cosine_trajectory(f: float, n: int, seed: int, phase: float = 0.0):
    """x = A cos(2 pi f t + phase) along a random unit axis + offset; also the oriented-PC1 phase shift."""
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    amplitude = rng.uniform(0.05, 0.3)
    t = np.arange(n) / RATE
    positions = amplitude * np.cos(2 * np.pi * f * t + phase)[:, None] * axis + rng.uniform(-1, 1, size=3)
    # Oriented PC1 = axis with its largest-magnitude component positive: projection = ±A cos.
    flip = math.pi if axis[np.abs(axis).argmax()] < 0 else 0.0
    expected = torch.from_numpy(2 * np.pi * f * t + phase + flip)
    return torch.from_numpy(positions), expected, t


class TestLabels:
    @pytest.mark.parametrize("f", [0.25, 0.5, 0.75, 1.0, 1.25, 1.5])
    @pytest.mark.parametrize("periods_per_hz", [20, 45])
    def test_cosine_gives_linear_phase(self, f, periods_per_hz):
        """Start and end at a maximum (k whole periods, last sample on the peak) and 2 s of padding
        a whole number of half-periods: the even mirror padding is then exact and the label is the
        linear phase 2 pi f t to < 0.002 rad everywhere, < 0.01 rad asserted."""
        k = 3 * int(periods_per_hz * f / 3)  # k / f s is a whole number of samples
        n = int(round(k * RATE / f)) + 1
        positions, expected, _ = cosine_trajectory(f, n, seed=int(100 * f) + k)
        labels = phase_labels(positions, RATE)
        assert labels.shape == (n,)
        error = circular_error(labels, expected)
        assert float(error.max()) < 0.01
        assert float(labels.abs().max()) <= math.pi

    @pytest.mark.parametrize("seed", range(12))
    def test_cosine_arbitrary_phase_and_length_edges(self, seed):
        """Arbitrary frequency in [0.2, 1.5] Hz, start phase and duration in [20, 60] s: edge effects.

        Measured over 300 such records (seeded; see docs/decisions/001-signal-conventions.md): the worst error is
        0.086 rad at >= 2 periods from either end (0.042 at >= 5 periods), 0.49 rad at >= 1 s,
        and up to 2.9 rad on the last samples (the even mirror padding turns the record around
        at a point that is not an extremum, and the FFT wraps the padded record around); the mean
        over the scored window [3 s, T - 1 s] is 0.0095 rad on average, 0.064 rad at worst.
        """
        rng = np.random.default_rng(1000 + seed)
        f = rng.uniform(0.2, 1.5)
        n = int(rng.uniform(20, 60) * RATE)
        positions, expected, t = cosine_trajectory(f, n, seed, phase=rng.uniform(-math.pi, math.pi))
        error = circular_error(phase_labels(positions, RATE), expected).numpy()
        distance = np.minimum(t, t[-1] - t)
        assert error[distance * f >= 2].max() < 0.12
        assert error[distance >= 1].max() < 0.6
        scored = (t >= 3) & (t <= t[-1] - 1)
        assert error[scored].mean() < 0.07

    def test_zero_at_maximum_of_oriented_pc1(self):
        """theta = 0 where the projection on the oriented PC1 peaks, pi at its minima (sign convention)."""
        rng = np.random.default_rng(7)
        f, n = 0.5, 3001
        t = np.arange(n) / RATE
        axis = np.array([-0.2, -0.9, 0.38])  # largest component negative: oriented PC1 = -axis
        axis /= np.linalg.norm(axis)
        # Non-sinusoidal but symmetric about its extrema (odd harmonic in phase), so the Hilbert
        # phase is exactly 0 at the peaks and pi at the troughs.
        s = np.cos(2 * np.pi * f * t) + 0.2 * np.cos(6 * np.pi * f * t)
        positions = torch.from_numpy(0.1 * s[:, None] * axis + 0.0005 * rng.normal(size=(n, 3)) + 0.5)
        labels = phase_labels(positions, RATE).numpy()
        projection = -s  # on the oriented PC1
        interior = slice(400, n - 400)
        peaks = [i for i in range(1, n - 1) if projection[i] >= projection[i - 1] and projection[i] > projection[i + 1]]
        peaks = [i for i in peaks if interior.start <= i < interior.stop]
        assert len(peaks) >= 8
        assert np.abs(np.angle(np.exp(1j * labels[peaks]))).max() < 0.05
        troughs = [i for i in range(interior.start, interior.stop) if projection[i] == projection[i - 60 : i + 60].min()]
        assert len(troughs) >= 8
        assert np.abs(np.angle(np.exp(1j * (labels[troughs] - np.pi)))).max() < 0.05
        # Increasing with time (over 5-sample steps: sample noise jitters single increments).
        assert (np.angle(np.exp(1j * (labels[interior][5:] - labels[interior][:-5]))) > 0).all()

    def test_batched_and_gaps(self):
        positions, expected, _ = cosine_trajectory(0.5, 2001, seed=5)
        batch = torch.stack([positions, positions.flip(0)])
        labels = phase_labels(batch, RATE)
        assert labels.shape == (2, 2001)
        torch.testing.assert_close(labels[0], phase_labels(positions, RATE))
        occluded = positions.clone()
        occluded[700:720] = float("nan")
        gap_labels = phase_labels(occluded, RATE)
        assert torch.isfinite(gap_labels).all()
        outside = torch.ones(2001, dtype=torch.bool)
        outside[650:770] = False
        assert float(circular_error(gap_labels, expected)[outside].max()) < 0.05


# --------------------------------------------------------------------------- circular


class TestCircular:
    def test_wrap_range_and_values(self):
        for dtype in (torch.float32, torch.float64):
            pi = torch.tensor(math.pi, dtype=dtype)
            # -pi (exactly representable input) maps to +pi: the interval is (-pi, pi].
            assert wrap(-pi) == pi and wrap(pi) == pi
            x = torch.tensor([0.0, 3 * math.pi, -3 * math.pi, 2 * math.pi, 7.0, -7.0, 1e-9, -1e-9], dtype=dtype)
            w = wrap(x)
            assert (w > -pi).all() and (w <= pi).all()
            torch.testing.assert_close(torch.cos(w), torch.cos(x), atol=1e-5, rtol=0)
            torch.testing.assert_close(torch.sin(w), torch.sin(x), atol=1e-5, rtol=0)
            torch.testing.assert_close(w[4:], torch.tensor([7.0 - 2 * math.pi, -7.0 + 2 * math.pi, 1e-9, -1e-9], dtype=dtype))

    @given(st.floats(-1e3, 1e3, allow_nan=False))
    @settings(max_examples=200, deadline=None)
    def test_wrap_property(self, value):
        x = torch.tensor(value, dtype=torch.float64)
        w = wrap(x)
        assert -math.pi < float(w) <= math.pi
        assert math.cos(float(w)) == pytest.approx(math.cos(value), abs=1e-9)
        assert math.sin(float(w)) == pytest.approx(math.sin(value), abs=1e-9)

    def test_circular_error(self):
        a = torch.tensor([0.1, 3.0, -3.0, 0.0, float("nan"), 1.0])
        b = torch.tensor([-0.1, -3.0, 3.0, math.pi, 0.0, float("nan")])
        e = circular_error(a, b)
        torch.testing.assert_close(e[:4], torch.tensor([0.2, 2 * math.pi - 6.0, 2 * math.pi - 6.0, math.pi]))
        assert torch.isnan(e[4:]).all()
        # Symmetric, in [0, pi], invariant to 2 pi shifts.
        g = torch.Generator().manual_seed(0)
        x, y = 10 * torch.randn(100, generator=g, dtype=torch.float64), 10 * torch.randn(100, generator=g, dtype=torch.float64)
        torch.testing.assert_close(circular_error(x, y), circular_error(y, x))
        torch.testing.assert_close(circular_error(x + 4 * math.pi, y), circular_error(x, y))
        assert (circular_error(x, y) >= 0).all() and (circular_error(x, y) <= math.pi).all()
        torch.testing.assert_close(circular_error(x, y), torch.angle(torch.exp(1j * (y - x))).abs())

    def test_per_trajectory_error_masks(self):
        error = torch.tensor([[1.0, 2.0, 3.0, 4.0], [0.5, float("nan"), 1.5, 9.0], [1.0, 1.0, 1.0, 1.0]])
        mask = torch.tensor([[True, True, False, False], [True, True, True, False], [False, False, False, False]])
        out = per_trajectory_error(error, mask)
        torch.testing.assert_close(out[:2], torch.tensor([1.5, 1.0]))  # NaN in the mask is skipped
        assert torch.isnan(out[2])  # nothing scored
        batch = per_trajectory_error(error.expand(2, 3, 4), mask.expand(2, 3, 4))
        assert batch.shape == (2, 3)

    def test_set_summary(self):
        s = set_summary(torch.tensor([1.0, 2.0, 3.0, float("nan")]))
        assert s["n"] == 3
        assert s["mean"] == pytest.approx(2.0)
        assert s["std"] == pytest.approx(math.sqrt(2 / 3))  # population std
        empty = set_summary(torch.tensor([float("nan")]))
        assert empty["n"] == 0 and math.isnan(empty["mean"]) and math.isnan(empty["std"])

    @pytest.mark.parametrize("m", [2, 3, 7, 100])
    def test_order_parameter(self, m):
        torch.testing.assert_close(order_parameter(torch.full((m,), 0.7)), torch.tensor(1.0))
        spread = torch.arange(m, dtype=torch.float64) * 2 * math.pi / m + 0.3
        assert float(order_parameter(spread)) < 1e-12
        batch = torch.stack([torch.full((m,), -2.0, dtype=torch.float64), spread])
        torch.testing.assert_close(order_parameter(batch), torch.tensor([1.0, 0.0], dtype=torch.float64), atol=1e-12, rtol=0)
        # Invariant to a common rotation and to 2 pi wraps.
        torch.testing.assert_close(order_parameter(spread[:1].expand(m) + 2 * math.pi), torch.tensor(1.0, dtype=torch.float64))


# --------------------------------------------------------------------------- features


ADAPTIVE_SCALES = [s for s in getattr(features_module, "SCALES", ("none", "running")) if s != "none"]


def plain_features(**options) -> FeatureConfig:
    """A FeatureConfig with the first-cycle options (half_cycle_centre, harmonic_centre) and the
    drift gate off unless ``options`` turn them on: the schema's defaults, the shipped
    estimator's, have them on."""
    return FeatureConfig(**{"half_cycle_centre": False, "harmonic_centre": False, "drift_gate": False, **options})


def calibrated_sine(n: int = 4000, amplitude: float = 0.1, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    theta = 2 * np.pi * np.cumsum(0.6 + 0.2 * np.sin(2 * np.pi * t / 13)) / RATE
    x = amplitude * np.stack([np.cos(theta), 0.2 * np.sin(theta), 0.05 * np.cos(2 * theta)], -1)
    return torch.from_numpy(x + 0.001 * rng.normal(size=x.shape))


class TestFeatures:
    @pytest.mark.parametrize("scale", getattr(features_module, "SCALES", ("none", "running")))
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_offline_equals_streaming_loop(self, scale, dtype):
        config = FeatureConfig(scale=scale)
        positions = torch.stack([calibrated_sine(600, seed=0), calibrated_sine(600, 0.3, seed=1)]).to(dtype)
        positions[0, 100:130] = float("nan")
        positions[1, 0:5] = float("nan")
        positions[1, 200, 2] = float("nan")
        offline, valid = features_offline(positions, RATE, config)
        assert offline.shape == (2, 600, 6) and valid.shape == (2, 600)
        state = FeatureState.initial((2,), config, dtype)
        for t in range(600):
            f, v, state = feature_step(state, positions[:, t], RATE, config)
            assert torch.equal(v, valid[:, t])
            same = torch.where(torch.isnan(f), torch.zeros_like(f), f) == torch.where(
                torch.isnan(offline[:, t]), torch.zeros_like(f), offline[:, t]
            )
            assert same.all() and torch.equal(torch.isnan(f), torch.isnan(offline[:, t]))
        # Invalid: the first seen sample, occluded samples; valid: a seen sample with a seen predecessor.
        assert not valid[0, 0] and valid[0, 1] and not valid[0, 100:130].any() and valid[0, 130]
        assert not valid[1, :6].any() and valid[1, 6] and not valid[1, 200] and valid[1, 201]
        assert torch.isnan(offline[~valid]).all() and torch.isfinite(offline[valid]).all()

    def test_velocity_after_gap_is_difference_over_gap(self):
        config = FeatureConfig(scale="none")
        positions = calibrated_sine(300)
        positions[100:110] = float("nan")  # last seen 99, next seen 110: 11 sample intervals
        features, valid = features_offline(positions, RATE, config)
        torch.testing.assert_close(features[110, 3:], (positions[110] - positions[99]) * RATE / 11)
        torch.testing.assert_close(features[111, 3:], (positions[111] - positions[110]) * RATE)
        torch.testing.assert_close(features[50, :3], positions[50])
        torch.testing.assert_close(features[50, 3:], (positions[50] - positions[49]) * RATE)
        assert valid[99] and not valid[100:110].any() and valid[110]
        # Unbatched input (batch shape ()) works for every scale, with the same validity.
        for scale in ADAPTIVE_SCALES:
            scaled, scaled_valid = features_offline(positions, RATE, FeatureConfig(scale=scale))
            assert torch.equal(scaled_valid, valid) and torch.isfinite(scaled[110]).all()

    def test_short_buffer_counts_as_its_samples_and_the_centre_converges_in_two_cycles(self):
        config = plain_features(handover_s=20.0)
        # a 3-sample buffer at the turning point: its centre is one amplitude off the true one
        offset = calibrated_sine(2000) - calibrated_sine(2000)[:3].mean(0)
        period = int(RATE / 0.6)

        def centre_error(calibration_samples, at, config=config):
            state = FeatureState.initial((), config, torch.float64, calibration_samples=calibration_samples)
            for t in range(at):
                _, _, state = feature_step(state, offset[t], RATE, config)
            return float((running_centre(state, RATE, config) - offset.mean(0)).norm() / 0.1)

        assert centre_error(3, 0) > 0.9
        # the buffer weighs as 3 samples, and once a whole cycle has been timed the centre is its
        # mean: right, where the running mean of everything seen is still off
        assert centre_error(3, 2 * period) < 0.03
        assert centre_error(3, 3 * period) < 0.03
        assert centre_error(3, 2 * period, plain_features(handover_s=None)) > 0.05
        cold = centre_error(None, 2 * period)  # a buffer worth "infinitely many" samples: slow relaxation
        assert cold > 0.5
        # a long buffer (or a whole trajectory) keeps the plain exponential weights from the start
        handover = int(config.handover_s * RATE)
        long, whole = (features_offline(offset, RATE, config, torch.eye(3, dtype=torch.float64), samples)[0]
                       for samples in (handover, None))  # beyond the hand-over, no warm start
        torch.testing.assert_close(long, whole, equal_nan=True)

    @staticmethod
    def _after_short_buffer(offset: torch.Tensor, config: FeatureConfig) -> FeatureState:
        state = FeatureState.initial((), config, torch.float64, calibration_samples=3)
        for t in range(len(offset)):
            _, _, state = feature_step(state, offset[t], RATE, config)
        return state

    def test_whole_cycle_mean_is_the_centre_of_an_asymmetric_stroke(self):
        """A stroke whose midrange is not its mean (a person's): the centre is its mean."""
        config = plain_features(handover_s=20.0)
        t = torch.arange(1000, dtype=torch.float64) / RATE
        theta = 2 * math.pi * 0.7 * t
        x = 0.1 * (torch.cos(theta) + 0.3 * torch.cos(2 * theta))  # mean 0, midrange 0.03 m
        stroke = torch.stack([x, 0.02 * torch.sin(theta), torch.zeros_like(x)], -1) + 0.05
        offset = stroke - stroke[:3].mean(0)
        true_centre = 0.05 - stroke[:3].mean(0)
        state = self._after_short_buffer(offset, config)
        midrange = (offset.max(0).values + offset.min(0).values) / 2
        assert float((midrange - true_centre).norm()) > 0.025  # what an envelope's midrange would give
        assert state.cycle[3] == 1
        assert float((running_centre(state, RATE, config) - true_centre).norm()) < 0.002

    @staticmethod
    def _drifting(n: int, drift_m: float) -> tuple[torch.Tensor, torch.Tensor]:
        """A calibrated stroke whose centre drifts by ``drift_m`` along the axis (a 20 s period),
        after a 200-sample buffer: positions ``[n, 3]`` and the true centre along x ``[n]``."""
        t = torch.arange(n, dtype=torch.float64) / RATE
        drift = drift_m * torch.sin(2 * math.pi * 0.05 * t)
        stroke = calibrated_sine(n)
        stroke[:, 0] += drift
        start = stroke[:200].mean(0)
        return stroke - start, drift - start[0]

    @staticmethod
    def _centres(offset: torch.Tensor, config: FeatureConfig) -> tuple[torch.Tensor, torch.Tensor]:
        """The centre along x ``[n]`` and the drift gate ``[n]`` after each sample, after a 200-sample buffer."""
        state, centres, gates = FeatureState.initial((), config, torch.float64, calibration_samples=200), [], []
        for k in range(len(offset)):
            _, _, state = feature_step(state, offset[k], RATE, config)
            centres.append(running_centre(state, RATE, config)[0])
            gates.append(state.drift_gate)
        return torch.stack(centres), torch.stack(gates)

    def test_the_drift_gate_takes_a_drifting_centre_from_the_whole_cycle(self):
        """``drift_gate`` (record 058): where the running mean (3 s, twice) lags a drift, the centre
        is the whole-cycle mean, which lags it by about a cycle; after a whole-trajectory
        calibration nothing changes."""
        offset, truth = self._drifting(3000, 0.05)  # 50 mm along the axis
        gated, handed_over = plain_features(handover_s=20.0, drift_gate=True), plain_features(handover_s=20.0)
        centre, gate = self._centres(offset, gated)
        error = (centre - truth)[1000:].abs().mean()  # 10-30 s: the hand-over is mostly done
        assert error < 0.6 * (self._centres(offset, handed_over)[0] - truth)[1000:].abs().mean()  # 15 against 34 mm
        assert gate[0] == 0.0 and gate[1000:].max() == 1.0  # shut until a whole cycle has been timed, then open
        frame = torch.eye(3, dtype=torch.float64)
        torch.testing.assert_close(features_offline(offset, RATE, gated, frame, None)[0],
                                   features_offline(offset, RATE, handed_over, frame, None)[0], equal_nan=True)

    def test_the_drift_gate_stays_shut_where_the_centre_holds_still(self):
        offset, _ = self._drifting(3000, 0.0)
        gated, handed_over = plain_features(handover_s=20.0, drift_gate=True), plain_features(handover_s=20.0)
        assert self._centres(offset, gated)[1].max() == 0.0
        frame = torch.eye(3, dtype=torch.float64)
        torch.testing.assert_close(features_offline(offset, RATE, gated, frame, 200)[0],
                                   features_offline(offset, RATE, handed_over, frame, 200)[0], equal_nan=True)

    def test_the_drift_gate_opens_with_the_lag_and_shuts_at_a_stop(self):
        """0 below 0.1 amplitudes of lag, 1 above 0.2, linear between; a whole cycle one of whose
        halves lasts over 3 times the other (a stop inside it) shuts it."""
        state = FeatureState.initial((5,), plain_features(handover_s=20.0, drift_gate=True), torch.float64)
        amplitude = float(torch.sqrt(2 * state.mean_square[0]))
        mean = torch.zeros(5, 3, dtype=torch.float64)
        mean[:, 0] = -amplitude * torch.tensor([0.05, 0.15, 0.3, 0.3, 0.3], dtype=torch.float64)  # behind, or ahead: |lag|
        half = torch.tensor([50.0, 50.0, 50.0, 149.0, 151.0], dtype=torch.float64)
        gate = drift_gate(state, mean, half, torch.full((5,), 50.0, dtype=torch.float64))
        torch.testing.assert_close(gate, torch.tensor([0.0, 0.5, 1.0, 1.0, 0.0], dtype=torch.float64))

    @staticmethod
    def _renewals(offset: torch.Tensor, config: FeatureConfig) -> int:
        """How many whole cycles are timed over ``offset`` after a 200-sample buffer."""
        state, renewals, last = FeatureState.initial((), config, torch.float64, calibration_samples=200), 0, None
        for k in range(len(offset)):
            _, _, state = feature_step(state, offset[k], RATE, config)
            if state.cycle[3] > 0 and (last is None or not torch.equal(state.cycle, last)):
                renewals, last = renewals + 1, state.cycle.clone()
        return renewals

    def test_turns_time_the_cycles_of_a_stroke_its_centre_runs_from(self):
        """``cycle_timing: turns`` times each half cycle at its turn, back ``TURN_LEVEL``
        amplitudes from the extreme, where the crossings of a level around the centre stop once
        the centre lags a drift (40 mm/s here) by more than the level; where nothing drifts
        both time every half cycle."""
        n = 1200  # 12 s at 0.6 +- 0.2 Hz: 14 half cycles
        t = torch.arange(n, dtype=torch.float64) / RATE
        still = calibrated_sine(n)
        drifting = still.clone()
        drifting[:, 0] += 0.04 * t
        turns, crossings = (plain_features(handover_s=20.0, cycle_timing=timing) for timing in ("turns", "crossings"))
        assert self._renewals(drifting - drifting[:200].mean(0), turns) >= 8
        assert self._renewals(drifting - drifting[:200].mean(0), crossings) <= 3
        assert abs(self._renewals(still - still[:200].mean(0), turns) - self._renewals(still - still[:200].mean(0), crossings)) <= 1

    def test_whole_cycle_mean_bridges_a_short_gap_and_forgets_a_long_one(self):
        config = plain_features(handover_s=20.0)
        clean = calibrated_sine(800) - calibrated_sine(800)[:3].mean(0)
        short, long = clean.clone(), clean.clone()
        short[400:412] = float("nan")  # 0.12 s: the samples are counted along the line across it
        long[400:460] = float("nan")  # 0.6 s: the half cycles being timed are discarded

        def centres(offset):
            """Centres ``[T, 3]``, whole cycles renewed so far ``[T]``, and the last state."""
            state, out, cycles = FeatureState.initial((), config, torch.float64, calibration_samples=3), [], []
            for t in range(len(offset)):
                _, _, state = feature_step(state, offset[t], RATE, config)
                out.append(running_centre(state, RATE, config))
                cycles.append(state.cycle)
            cycles = torch.stack(cycles)
            return torch.stack(out), torch.cat([torch.zeros(1), (cycles[1:] != cycles[:-1]).any(-1).cumsum(0)]), state

        (whole, whole_n, _), (bridged, bridged_n, _), (_, broken_n, _) = (centres(o) for o in (clean, short, long))
        assert bridged_n[-1] == whole_n[-1] and broken_n[-1] < whole_n[-1]
        # while the cycles spanning the short gap are the last ones, their mean is as without it
        # (compared where the renewals, which may come a sample apart, have come in both)
        same = (bridged_n[412:] == whole_n[412:]).nonzero()[:, 0] + 412
        assert len(same) > 350 and float((bridged[same] - whole[same]).norm(dim=-1).max()) < 0.001
        # right after the long gap no half cycle from before it is left (one may start right there)
        _, _, after_long = centres(long[:461])
        assert after_long.last_half[3] == 0 and after_long.half[3] <= 1

    @staticmethod
    def _ellipse(n: int, start_phase: float, hz: float = 0.5) -> torch.Tensor:
        """A clean 0.2 m x 4 cm ellipse centred on (0.05, -0.02, 0.01), starting at ``start_phase``."""
        theta = start_phase + 2 * math.pi * hz * torch.arange(n, dtype=torch.float64) / RATE
        return torch.stack([0.2 * torch.cos(theta) + 0.05, 0.04 * torch.sin(theta) - 0.02,
                            torch.full_like(theta, 0.01)], -1)

    def test_half_cycle_centre_centres_and_scales_before_the_first_whole_cycle(self):
        """Moving outward from mid-stroke, both turning points come within a cycle; from the
        second on, the centre and the amplitude are those of the half cycle between them, where
        the running mean and RMS still average a partial cycle."""
        config, plain = plain_features(handover_s=20.0, half_cycle_centre=True), plain_features(handover_s=20.0)
        stroke = self._ellipse(210, start_phase=-2.0)  # 0.5 Hz: top at 0.64 s, bottom at 1.64 s, turned by 2 s
        offset = stroke - stroke[:3].mean(0)
        true_centre = torch.tensor([0.05, -0.02, 0.01], dtype=torch.float64) - stroke[:3].mean(0)
        state, reference = self._after_short_buffer(offset, config), self._after_short_buffer(offset, plain)
        assert state.turns.tolist() == [1.0, 1.0, 1.0] and state.cycle[3] == 0  # both turns, no whole cycle yet
        half_error = float((running_centre(state, RATE, config) - true_centre).norm())
        running_error = float((running_centre(reference, RATE, plain) - true_centre).norm())
        assert half_error < 0.003 and running_error > 0.03
        amplitude = features_module.half_cycle(state, RATE)[2]  # sqrt(2 x mean square), as the running amplitude
        assert abs(float(amplitude) - 0.2) < 0.006 and abs(float(torch.sqrt(2 * reference.mean_square)) - 0.2) > 0.02
        # before the second turn the centre is the running mean's, as without the option
        early, early_plain = self._after_short_buffer(offset[:150], config), self._after_short_buffer(offset[:150], plain)
        assert early.turns.tolist() == [1.0, 1.0, 0.0]
        torch.testing.assert_close(running_centre(early, RATE, config), running_centre(early_plain, RATE, plain))

    def test_half_cycle_centre_does_not_take_the_first_sample_for_a_turn(self):
        """A stream that starts at the top and moves down has seen one turn at the bottom, not two."""
        config = plain_features(handover_s=20.0, half_cycle_centre=True)
        stroke = self._ellipse(150, start_phase=0.0)  # bottom at 1 s
        state = self._after_short_buffer(stroke - stroke[:3].mean(0), config)
        assert state.turns.tolist() == [1.0, 0.0, 1.0]
        with pytest.raises(PhaseRLError, match="model.features.half_cycle_centre"):
            plain_features(handover_s=None, half_cycle_centre=True)

    @pytest.mark.parametrize("start_phase", [0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    @pytest.mark.parametrize("timing, within", [("crossings", 1), ("turns", 5)])
    def test_half_cycle_centre_hands_over_when_the_whole_cycle_comes(self, start_phase, timing, within):
        """On a stroke whose midrange is not its mean, the first whole cycle is timed when it is
        without the option (within a sample; at the turns, whose level is in amplitudes taken
        around the centre, within a few), and its mean takes over: a wrong half-cycle centre
        could not keep itself in place by spoiling the timing."""
        t = torch.arange(700, dtype=torch.float64) / RATE
        theta = start_phase + 2 * math.pi * 0.4 * t
        x = 0.1 * (torch.cos(theta) + 0.3 * torch.cos(2 * theta))
        stroke = torch.stack([x, 0.02 * torch.sin(theta), torch.zeros_like(x)], -1) + 0.05
        offset = stroke - stroke[:3].mean(0)
        timed = []
        for config in (plain_features(handover_s=20.0, cycle_timing=timing),
                       plain_features(handover_s=20.0, half_cycle_centre=True, cycle_timing=timing)):
            state, first = FeatureState.initial((), config, torch.float64, calibration_samples=3), None
            for step in range(len(offset)):
                _, _, state = feature_step(state, offset[step], RATE, config)
                first = step if first is None and state.cycle[3] == 1 else first
            timed.append(first)
            if config.half_cycle_centre:
                assert features_module.half_cycle(state, RATE)[0] == 0
                torch.testing.assert_close(running_centre(state, RATE, config),
                                           running_centre(state, RATE, config, with_half_cycle=False))
        assert timed[0] is not None and abs(timed[1] - timed[0]) <= within

    @pytest.mark.parametrize("start_phase", [-2.0, 2.0])
    def test_half_cycle_centre_is_the_mean_of_a_stroke_that_dwells_at_one_end(self, start_phase):
        """A stroke with a flat end and a sharp other end (midrange 0.02 m off its mean): the half
        cycle between its turning points has its mean, the midpoint of the extremes has not."""
        config = plain_features(handover_s=20.0, half_cycle_centre=True)
        theta = start_phase + 2 * math.pi * 0.5 * torch.arange(230, dtype=torch.float64) / RATE
        x = 0.1 * (torch.cos(theta) + 0.2 * torch.cos(2 * theta))  # turning points at 0 and pi only
        stroke = torch.stack([x, 0.02 * torch.sin(theta), torch.zeros_like(x)], -1) + 0.05
        offset = stroke - stroke[:3].mean(0)
        true_centre = 0.05 - stroke[:3].mean(0)
        state = self._after_short_buffer(offset, config)
        assert state.turns.tolist() == [1.0, 1.0, 1.0] and state.cycle[3] == 0
        midpoint = (state.extremes[:3] + state.extremes[4:7]) / 2
        plain = plain_features(handover_s=20.0)
        running = self._after_short_buffer(offset, plain)
        half_error = float((running_centre(state, RATE, config) - true_centre).norm())
        assert float((midpoint - true_centre).norm()) > 2 * half_error  # (the early running axis still tilts)
        assert float((running_centre(running, RATE, plain) - true_centre).norm()) > 2 * half_error

    def test_half_cycle_centre_leaves_long_calibrations_alone(self):
        """After a whole-trajectory calibration or a buffer of 1 s or more no feature changes."""
        stroke = self._ellipse(400, start_phase=-2.0)
        offset = stroke - stroke.mean(0)
        frame = torch.eye(3, dtype=torch.float64)
        for samples in (None, 100, 2000):
            on, _ = features_offline(offset, RATE, plain_features(handover_s=20.0, half_cycle_centre=True), frame,
                                     calibration_samples=samples)
            off, _ = features_offline(offset, RATE, plain_features(handover_s=20.0), frame, calibration_samples=samples)
            torch.testing.assert_close(on, off, rtol=0, atol=0, equal_nan=True)

    HARMONIC = FeatureConfig(handover_s=20.0, half_cycle_centre=True, harmonic_centre=True)

    def _harmonic_run(self, offset: torch.Tensor, config: FeatureConfig, calibration_samples=3):
        """Features ``[T, 6]``, the harmonic fit's weights ``[T]`` and centres ``[T, 3]``, and the states."""
        state = FeatureState.initial((), config, torch.float64, calibration_samples=calibration_samples)
        features, weights, centres, states = [], [], [], []
        for t in range(len(offset)):
            f, _, state = feature_step(state, offset[t], RATE, config)
            weight, centre, _ = features_module.harmonic_fit(state, running_centre(state, RATE, config), RATE, config)
            features.append(f)
            weights.append(weight[0] if config.harmonic_centre else torch.zeros((), dtype=torch.float64))
            centres.append(centre)
            states.append(state)
        return torch.stack(features), torch.stack(weights), torch.stack(centres), states

    @pytest.mark.parametrize("start_phase", [-2.0, 0.2, 1.0, 3.0])
    def test_harmonic_centre_finds_the_centre_before_the_first_turn(self, start_phase):
        """From a tenth of a second after a 3-sample buffer until the second turning point (or the
        first whole cycle), the centre along the running axis is that of the oscillation fitted
        to what has been seen, where the running mean is the mean of part of a stroke; the
        statistics, the velocity and, from the second turn, every feature are as without it."""
        plain = plain_features(handover_s=20.0, half_cycle_centre=True)
        stroke = self._ellipse(380, start_phase=start_phase)
        offset = stroke - stroke[:3].mean(0)
        true_centre = torch.tensor([0.05, -0.02, 0.01], dtype=torch.float64) - stroke[:3].mean(0)
        on, weights, centres, states = self._harmonic_run(offset, self.HARMONIC)
        off, _, _, plain_states = self._harmonic_run(offset, plain)
        # (a stream that starts at a turning point sees its second turn there only when it has timed a whole cycle)
        second = next(t for t, s in enumerate(states) if s.turns[1] * s.turns[2] + s.cycle[3] > 0)
        assert (weights[10:second] == 1).all() and (weights[:10] == 0).all() and (weights[second:] == 0).all()
        axes = torch.stack([s.axis for s in states[10:second]])
        fitted_error = ((centres[10:second] - true_centre) * axes).sum(-1).abs()
        running = torch.stack([running_centre(s, RATE, plain) for s in plain_states[10:second]])
        assert float(fitted_error.max()) < 1e-6  # exact on a clean ellipse
        assert float(((running - true_centre) * axes).sum(-1).abs().max()) > 0.05
        # the position the network sees is taken around it, in units of the fitted amplitude: the
        # phase's cosine (but for the running axis's early tilt); the velocity and the statistics
        # are untouched
        theta = start_phase + 2 * math.pi * 0.5 * torch.arange(len(offset), dtype=torch.float64) / RATE
        assert float((on[10:second, 0] - torch.cos(theta[10:second])).abs().max()) < 0.06
        assert float((off[10:second, 0] - torch.cos(theta[10:second])).abs().max()) > 0.3
        torch.testing.assert_close(on[:, 3:], off[:, 3:], rtol=0, atol=0, equal_nan=True)
        torch.testing.assert_close(on[second:], off[second:], rtol=0, atol=0, equal_nan=True)
        for name in ("centre2", "mean_square", "velocity_square", "covariance", "axis", "extremes", "cycle"):
            torch.testing.assert_close(getattr(states[-1], name), getattr(plain_states[-1], name), rtol=0, atol=0)

    def test_harmonic_centre_with_marker_noise_beats_the_running_mean(self):
        """With 1 mm of marker noise the fit is within 15 mm from 0.6 s on (the integrals
        average the noise out), and on average within half the running mean's error."""
        plain = plain_features(handover_s=20.0, half_cycle_centre=True)
        for start_phase, seed in ((-2.0, 0), (1.0, 1), (3.0, 2)):
            stroke = self._ellipse(160, start_phase=start_phase)
            noise = 0.001 * torch.randn(stroke.shape, generator=torch.Generator().manual_seed(seed), dtype=stroke.dtype)
            offset = stroke + noise - (stroke + noise)[:3].mean(0)
            true_centre = torch.tensor([0.05, -0.02, 0.01], dtype=torch.float64) - (stroke + noise)[:3].mean(0)
            _, weights, centres, states = self._harmonic_run(offset, self.HARMONIC)
            _, _, _, plain_states = self._harmonic_run(offset, plain)
            axes = torch.stack([s.axis for s in states])
            running = torch.stack([running_centre(s, RATE, plain) for s in plain_states])
            fitted = torch.where(weights.unsqueeze(-1) > 0, centres, running)
            fitted_error = ((fitted - true_centre) * axes).sum(-1).abs()
            running_error = ((running - true_centre) * axes).sum(-1).abs()
            assert float(fitted_error[60:].max()) < 0.015
            assert float(fitted_error.mean()) < 0.5 * float(running_error.mean())

    def test_harmonic_centre_gives_way_where_the_stroke_is_not_harmonic(self):
        """A stroke with a strong second harmonic (a flat end) leaves more of itself unexplained
        than ``HARMONIC_RESIDUAL`` once the fit has seen its turning point: the running centre
        is kept there, while a harmonic stroke's fit is kept throughout."""
        plain = plain_features(handover_s=20.0, half_cycle_centre=True)
        kept = []
        for second_harmonic in (0.0, 0.3):
            theta = 1.0 + 2 * math.pi * 0.5 * torch.arange(200, dtype=torch.float64) / RATE
            x = 0.1 * (torch.cos(theta) + second_harmonic * torch.cos(2 * theta))
            stroke = torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1) + 0.05  # only x moves
            _, weights, centres, states = self._harmonic_run(stroke - stroke[:3].mean(0), self.HARMONIC)
            running = torch.stack([running_centre(s, RATE, plain) for s in states])
            assert (weights[10:150] == 1).all()  # (until the second turn, at 1.7 s)
            kept.append((centres[10:150] != running[10:150]).any(-1).double().mean())
        assert kept[0] == 1 and kept[1] < 0.5

    def test_harmonic_centre_gives_way_to_a_slow_fit_a_gap_and_a_long_buffer(self):
        """A fitted frequency under the band (what a dwell at a turning point fits) is no fit; a
        gap ends the fit; after a buffer of 0.3 s or more, or a whole-trajectory calibration,
        no feature changes."""
        plain = plain_features(handover_s=20.0, half_cycle_centre=True)
        for hz, acts in ((0.2, False), (0.4, True)):
            slow = self._ellipse(80, start_phase=-2.0, hz=hz)
            _, weights, centres, plain_states = self._harmonic_run(slow - slow[:3].mean(0), self.HARMONIC)
            running = torch.stack([running_centre(s, RATE, plain) for s in plain_states])
            assert bool((weights[20:] == 1).all()) and bool(torch.equal(centres[20:], running[20:])) is not acts
        stroke = self._ellipse(200, start_phase=-2.0)
        gapped = stroke.clone()
        gapped[40:43] = float("nan")
        _, weights, _, states = self._harmonic_run(gapped - stroke[:3].mean(0), self.HARMONIC)
        assert (weights[20:40] == 1).all() and (weights[40:] == 0).all() and states[-1].harmonic[1] == 1
        frame = torch.eye(3, dtype=torch.float64)
        offset = stroke - stroke.mean(0)
        for samples in (None, 30, 100):
            on, _ = features_offline(offset, RATE, self.HARMONIC, frame, calibration_samples=samples)
            off, _ = features_offline(offset, RATE, plain, frame, calibration_samples=samples)
            torch.testing.assert_close(on, off, rtol=0, atol=0, equal_nan=True)
        _, weights, _, _ = self._harmonic_run(offset, self.HARMONIC, calibration_samples=20)
        assert float(weights.max()) == pytest.approx(0.5)  # fading out between 10 and 30 samples
        with pytest.raises(PhaseRLError, match="model.features.harmonic_centre"):
            plain_features(handover_s=20.0, harmonic_centre=True)  # half_cycle_centre: False

    def test_skipping_the_harmonic_fit_where_it_cannot_act_changes_no_feature(self, monkeypatch):
        """The eager step skips the fit once no entry can use it (past the second turn, or a
        buffer of 0.3 s or more): the features are bit for bit those of the step that keeps it."""
        stroke = torch.stack([self._ellipse(400, start_phase=p) for p in (-2.0, 1.0, 3.0)])
        offset = stroke - stroke[:, :3].mean(1, keepdim=True)
        frame = torch.eye(3, dtype=torch.float64).expand(3, 3, 3)
        for samples in (3, 50):
            skipped, _ = features_offline(offset, RATE, self.HARMONIC, frame, calibration_samples=samples)
            with monkeypatch.context() as patch:
                patch.setattr(features_module, "_fitting", lambda state, rate, config: config.harmonic_centre)
                computed, _ = features_offline(offset, RATE, self.HARMONIC, frame, calibration_samples=samples)
            torch.testing.assert_close(skipped, computed, rtol=0, atol=0, equal_nan=True)

    def test_skipping_the_whole_cycle_after_the_hand_over_changes_no_feature(self, monkeypatch):
        config = plain_features(handover_s=4.0)  # evidence passes 400 samples two thirds through
        offset = calibrated_sine(600) - calibrated_sine(600)[:3].mean(0)
        frame = torch.eye(3, dtype=torch.float64)
        skipped, _ = features_offline(offset, RATE, config, frame, calibration_samples=3)
        monkeypatch.setattr(features_module, "_in_handover", lambda state, rate, config: True)
        computed, _ = features_offline(offset, RATE, config, frame, calibration_samples=3)
        torch.testing.assert_close(skipped, computed, rtol=0, atol=0, equal_nan=True)
        short, _ = features_offline(offset, RATE, plain_features(handover_s=None), frame, calibration_samples=3)
        assert not torch.allclose(short[250:390], computed[250:390])  # the hand-over did act before

    @pytest.mark.slow
    @pytest.mark.parametrize("scale", ADAPTIVE_SCALES)
    def test_adaptive_scale_is_amplitude_invariant_after_transient(self, scale):
        config = FeatureConfig(scale=scale)
        tau = config.time_constant_s
        start = int(round(13 * tau * RATE))  # the priors have decayed by ~exp(-13) (two stages)
        base = calibrated_sine(start + 1000, amplitude=0.1)
        reference, _ = features_offline(base, RATE, config)
        for gain in (0.1, 0.5, 3.0, 10.0):
            scaled, _ = features_offline(base * gain, RATE, config)
            difference = (scaled - reference).abs()
            assert float(difference[start:].max()) < 1e-3
            assert float(difference[1:50].max()) > 1e-3  # the transient is real
            # Centre offsets are removed too (running centre), after the same transient.
            shifted, _ = features_offline(base * gain + torch.tensor([0.05, -0.02, 0.01]).double(), RATE, config)
            assert float((shifted - reference)[start:].abs().max()) < 1e-3
