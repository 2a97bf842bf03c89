"""The Ziegler-Nichols detector on a linear plant whose ultimate gain and period are analytic."""

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from tuning.zn import decay_ratio, ultimate_gain, zn_rules

TAU, THETA = 1.0, 0.3  # first-order lag with dead time, unit static gain


def _p_loop_error(kp, *, dt=1e-3, t_end=60.0):
    """e = r - y of y' = (u(t - theta) - y) / tau, u = kp e, after a unit set-point step."""
    n, lag = int(t_end / dt), int(round(THETA / dt))
    a = math.exp(-dt / TAU)
    u = np.zeros(n + lag)
    y, e = 0.0, np.zeros(n)
    for i in range(n):
        e[i] = 1.0 - y
        u[i + lag] = kp * e[i]
        y = u[i] + (y - u[i]) * a  # exact for u held over the step
    return np.arange(n) * dt, e


def test_detector_separates_decay_from_growth():
    t = np.linspace(0, 50, 20001)
    assert decay_ratio(np.exp(-0.05 * t) * np.sin(t)) < 0.5
    assert decay_ratio(np.exp(0.02 * t) * np.sin(t)) > 1.2
    assert decay_ratio(np.sin(t)) == pytest.approx(1.0, abs=0.02)
    assert decay_ratio(1 - np.exp(-t)) == 0.0  # no oscillation at all


def test_ultimate_gain_of_a_lag_with_dead_time():
    # phase crossover: theta w + atan(tau w) = pi; Ku = |1 / G(i w)| = sqrt(1 + (tau w)^2)
    w = brentq(lambda w: THETA * w + math.atan(TAU * w) - math.pi, 1e-3, math.pi / THETA)
    ku_exact, tu_exact = math.hypot(1.0, TAU * w), 2 * math.pi / w
    found = ultimate_gain(_p_loop_error, 1.0, 10.0)
    # measured Ku 5.856 vs 5.890 (0.6 %), Tu 1.085 vs 1.082 (0.3 %): the bisection stops at 1 %
    # and the 60-tau horizon biases the detector low; the issue asks 5 %
    assert found.ku == pytest.approx(ku_exact, rel=0.05)
    assert found.tu == pytest.approx(tu_exact, rel=0.05)
    rules = zn_rules(found.ku, found.tu)
    assert rules["pi"]["kp"] == pytest.approx(0.45 * found.ku)
    assert rules["pid"]["kd"] == pytest.approx(0.6 * found.ku * found.tu / 8)


def test_bad_bracket_is_refused():
    with pytest.raises(ValueError, match="sustain"):
        ultimate_gain(_p_loop_error, 30.0, 40.0)
