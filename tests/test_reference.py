"""Exact mode against an independent event-driven SciPy solution (tests/reference.py).

The hybrid orbit is irregular in the long run, so the comparison is on
well-defined quantities: the first impacts' times and speeds, and window averages.
"""

import dataclasses

import numpy as np
import pytest
import reference as ref

import afmjax as aj

DTS = (4e-9, 2e-9, 1e-9, 0.5e-9)


@pytest.fixture(scope="module")
def thesis_impacts():
    """First 8 impacts of thesis-single from rest (clean impacts at ~0.03-0.05 m/s)."""
    p = aj.get_preset("thesis-single").params
    T, V, _ = ref.solve(ref.constants_from(p, 6e-9), 40.0)
    out = {}
    for x64 in (True, False):
        for dt in DTS:
            run = aj.make_run(p, dt=dt, periods=4, window=1, x64=x64)
            t, s = aj.impact_list(aj.simulate(p, aj.flat(6e-9), run), run)
            assert len(t) >= 8
            out[x64, dt] = (np.max(np.abs(t[:8] * 1e6 - T[:8])), np.max(np.abs(s[:8] * 1e3 - V[:8]) / V[:8]))
    return out


@pytest.mark.parametrize("x64", [True, False])
def test_first_impacts_converge_with_measured_order(thesis_impacts, x64):
    t_err = np.array([thesis_impacts[x64, dt][0] for dt in DTS])
    v_err = np.array([thesis_impacts[x64, dt][1] for dt in DTS])
    order_t = np.polyfit(np.log(DTS), np.log(t_err), 1)[0]
    order_v = np.polyfit(np.log(DTS), np.log(v_err), 1)[0]
    # measured (float64): order 1.4 in impact time and 1.3 in speed over 4..0.5 ns (second order
    # between impacts, the located crossing adds a small first-order part); float32 the same to
    # 1 ns and floors below. Bounds sit below the measured orders, not at 2.
    assert order_t > 1.1
    assert order_v > 1.0
    # at the default 1 ns: measured 1.4e-5 us (f64), 1.5e-5 us (f32) and 1.4e-5 relative speed
    assert t_err[2] < 5e-5  # us, i.e. 0.05 ns, 1/70000 of a period
    assert v_err[2] < 5e-5


def test_window_averages_match_reference_on_tapping():
    # from rest, 300 periods (~9 amplitude time constants), last 20 periods, b = 0.9 A_f
    p = dataclasses.replace(aj.get_preset("tapping").params, base=45e-9)
    c = ref.constants_from(p, 0.0)
    period = 1e6 / float(p.f[0])
    per, win = 300, 20
    _, _, pieces = ref.solve(c, per * period)
    tt = np.linspace((per - win) * period, per * period, 400001)
    z = ref.sample(pieces, tt)
    th = c["wd"] * tt
    u = (tt - tt[0]) / (tt[-1] - tt[0])
    w = (4 * u * (1 - u)) ** 2  # the same taper as afmjax's lock-in, to compare like with like
    X = 2 * np.trapezoid(w * z * np.sin(th), tt) / np.trapezoid(w, tt)
    Y = 2 * np.trapezoid(w * z * np.cos(th), tt) / np.trapezoid(w, tt)
    mean = np.trapezoid(z, tt) / (tt[-1] - tt[0])
    for x64 in (True, False):
        run = aj.make_run(p, dt=1e-9, periods=per, window=win, start="rest", x64=x64)
        s = aj.summary(aj.simulate(p, aj.flat(0.0), run), p, run)
        # measured: amplitude within 1e-4 relative, phase within 0.03 deg, mean deflection within
        # 0.3 %; the bounds allow the irregular orbit's window-to-window scatter (~1e-4)
        assert s["tones"][0]["amplitude_nm"] == pytest.approx(np.hypot(X, Y), rel=5e-4)
        assert s["tones"][0]["phase_deg"] == pytest.approx(np.degrees(np.arctan2(Y, X)), abs=0.1)
        assert s["mean_deflection_nm"] == pytest.approx(mean, rel=2e-2)
