"""EWMA, CUSUM and Shewhart charts against values worked by hand."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.drift import Baseline, DriftSettings, cusum, detect_drift, estimate_baseline, ewma


def test_baseline_is_the_mean_and_the_moving_range_sigma() -> None:
    # moving ranges 2, 1, 3 -> MR-bar 2 -> sigma 2 / 1.128
    b = estimate_baseline([10.0, 12.0, 11.0, 14.0])
    assert b.mean == pytest.approx(11.75)
    assert b.sigma == pytest.approx(2.0 / 1.128)
    assert b.n == 4


@pytest.mark.parametrize("bad", [[], [1.0], [1.0, float("nan")], [[1.0, 2.0]]])
def test_baseline_refuses_too_few_or_non_finite_values(bad: list) -> None:
    with pytest.raises(ValueError):
        estimate_baseline(bad)


def test_ewma_by_hand() -> None:
    # z1 = 0.2*1 + 0.8*0 = 0.2; z2 = 0.2*2 + 0.8*0.2 = 0.56; z3 = 0.2*0 + 0.8*0.56 = 0.448
    z = ewma(np.array([1.0, 2.0, 0.0]), 0.0, 0.2)
    np.testing.assert_allclose(z, [0.2, 0.56, 0.448])


def test_cusum_by_hand() -> None:
    # target 10, k 0.5: C+ = max(0, x - 10.5 + C+), C- = max(0, 9.5 - x + C-)
    pos, neg = cusum(np.array([11.0, 12.0, 9.0, 8.0]), 10.0, 0.5)
    np.testing.assert_allclose(pos, [0.5, 2.0, 0.5, 0.0])
    np.testing.assert_allclose(neg, [0.0, 0.0, 0.5, 2.0])


def test_ewma_limits_widen_to_their_asymptote() -> None:
    b = Baseline(mean=0.0, sigma=1.0, n=10)
    r = detect_drift(np.zeros(200), b)
    # i = 1: 3 * sqrt(0.2/1.8 * (1 - 0.8^2)) = 3 * sqrt(0.04) = 0.6
    assert r.ewma_ucl[0] == pytest.approx(0.6)
    assert r.ewma_ucl[-1] == pytest.approx(3 * np.sqrt(0.2 / 1.8))
    assert r.control_limits()["ewma_ucl"] == pytest.approx(1.0)
    assert r.first_drift is None


def test_a_step_is_flagged_by_the_cusum_at_the_point_worked_by_hand() -> None:
    # mu 0, sigma 1: K = 0.5, H = 4. A step of +1.5 adds 1.0 to C+ per point, so C+ passes 4
    # at the fifth point of the step (C+ = 5 > 4; the fourth gives exactly 4, not above).
    # The EWMA of the same step: z = 0.3, 0.54, 0.732, 0.886, 1.009 against the limits of
    # points 6..10 of the series, 0.983, 0.987, 0.990, 0.991, 0.994: out at the fifth too.
    b = Baseline(mean=0.0, sigma=1.0, n=10)
    x = np.r_[np.zeros(5), np.full(10, 1.5)]
    r = detect_drift(x, b)
    assert int(np.flatnonzero(r.cusum_signal)[0]) == 5 + 4
    assert int(np.flatnonzero(r.ewma_signal)[0]) == 5 + 4
    assert not r.shewhart.any()  # 1.5 sigma never crosses 3 sigma
    assert r.first_drift == 9
    np.testing.assert_allclose(r.cusum_pos[5:10], [1.0, 2.0, 3.0, 4.0, 5.0])


def test_a_single_outlier_is_a_shewhart_signal_and_a_low_shift_flags_too() -> None:
    b = Baseline(mean=1.0, sigma=0.1, n=10)
    r = detect_drift([1.0, 1.0, 1.31, 1.0], b)
    assert r.shewhart.tolist() == [False, False, True, False]
    # 2 sigma low: z = 0.96, 0.928, 0.9024 against 0.94, 0.9232, 0.9141: out at the third.
    low = detect_drift(np.full(12, 0.8), b)
    assert low.ewma_signal.tolist() == [False, False] + [True] * 10


def test_settings_are_checked() -> None:
    with pytest.raises(ValueError):
        DriftSettings(ewma_lambda=0.0)
    with pytest.raises(ValueError):
        DriftSettings(cusum_h=-1.0)
    with pytest.raises(ValueError):
        detect_drift([1.0, float("inf")], Baseline(0.0, 1.0, 2))


@pytest.mark.parametrize("value", [0.1, 0.3, 0.7, 123.456, 0.0])
def test_a_constant_series_is_never_flagged(value: float) -> None:
    # The float mean of twenty 0.1s is 0.10000000000000002 and the baseline sigma is 0:
    # without a rounding floor every point was a Shewhart and CUSUM signal.
    x = np.full(40, value)
    base = estimate_baseline(x[:20])
    assert base.sigma == 0.0
    r = detect_drift(x, base)
    assert r.first_drift is None
    assert not (r.shewhart.any() or r.ewma_signal.any() or r.cusum_signal.any())


def test_a_constant_baseline_still_flags_a_real_step() -> None:
    x = np.full(40, 0.1)
    x[30:] += 1e-9  # a nanometre: far below a tracker's resolution, far above rounding
    r = detect_drift(x, estimate_baseline(x[:20]))
    assert r.first_drift == 30
    assert r.shewhart[30:].all() and not r.shewhart[:30].any()
