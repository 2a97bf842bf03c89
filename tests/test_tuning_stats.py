"""Paired bootstrap ratios (tuning.stats): cases with known answers."""

import numpy as np
import pytest

import afmjax as aj
from tuning.stats import paired_ratio


def test_an_exact_multiple_has_a_zero_width_interval():
    # a method whose every run is half ZN's on the same replica: the ratio is 0.5 in every resample
    rng = np.random.default_rng(1)
    zn = rng.lognormal(0.0, 0.5, size=(3, 32))
    r = paired_ratio(0.5 * zn, zn)
    assert r["robust"] == pytest.approx(0.5) and r["robust_ci"] == pytest.approx((0.5, 0.5))
    assert all(ci == pytest.approx((0.5, 0.5)) for ci in r["surfaces_ci"])


def test_interval_matches_the_delta_method_and_pairing_narrows_it():
    # one surface, a = b x (1 + e), b lognormal with a 50 % spread, e ~ N(0, 0.1^2) independent:
    # the ratio of means has standard error ~ 0.1 / sqrt(n) (the delta method, b's spread
    # cancels because a and b share it); unpaired resampling would see b's 50 % spread instead
    rng = np.random.default_rng(2)
    n = 400
    b = rng.lognormal(0.0, 0.5, size=(1, n))
    a = 0.8 * b * (1 + 0.1 * rng.standard_normal((1, n)))
    r = paired_ratio(a, b, resamples=4000)
    lo, hi = r["robust_ci"]
    # the true ratio of expectations is 0.8; the 95 % half width is ~1.96 x 0.8 x 0.1 / sqrt(n)
    half = 1.96 * 0.8 * np.sqrt(np.mean((b * 0.1) ** 2)) / np.mean(b) / np.sqrt(n)
    assert lo < 0.8 < hi
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.15)  # bootstrap scatter at 4000 resamples: ~3 %
    # unpaired (independent indices for a and b) the interval is several times wider
    shuffled = paired_ratio(a, b[:, rng.permutation(n)], resamples=4000)["robust_ci"]
    assert shuffled[1] - shuffled[0] > 3 * (hi - lo)


def test_worst_case_ratio_and_bad_shapes():
    zn = np.array([[1.0, 1.2, 0.8], [4.0, 4.4, 3.6]])
    better = np.array([[2.0, 2.4, 1.6], [1.0, 1.1, 0.9]])  # worse on the easy surface, better on the hard one
    r = paired_ratio(better, zn, robust="worst")
    assert r["robust"] == pytest.approx(2.0 / 4.0)  # worst of the method (2.0) over worst of ZN (4.0)
    assert r["surfaces"] == pytest.approx([2.0, 0.25])
    with pytest.raises(aj.ParameterError, match="paired runs"):
        paired_ratio(zn, zn[:, :2])
    with pytest.raises(aj.ParameterError, match="replicas"):
        paired_ratio(zn[:, :1], zn[:, :1])
