"""The loop wired into the scan: a lock-in PI loop on `tapping` over a flat sample."""

import dataclasses

import numpy as np
import pytest

import afmjax as aj
from afmjax.loop import make_control

B0 = 45e-9  # the loop starts at b = A_r above the flat sample at 0


@pytest.fixture(scope="module")
def settled():
    p = aj.replace(aj.get_preset("tapping").params, base=B0)
    control, spec = make_control(
        "pi", ki=2e4, setpoint=0.9, estimator="lockin", lockin_bandwidth=20e3, b_min=0.0, b_max=200e-9
    )
    run = aj.make_run(p, dt=1e-9, periods=300, window=50, start="free", loop=spec)
    return p, aj.summary(aj.simulate(p, aj.flat(0.0), run, control=control), p, run)


def test_lockin_pi_loop_holds_the_setpoint(settled):
    _, s = settled
    # the loop's own estimate and the window's first harmonic both sit at A_r = 45 nm
    assert s["amplitude_estimate_final_nm"] == pytest.approx(45.0, rel=1e-2)
    assert s["tones"][0]["amplitude_nm"] == pytest.approx(45.0, rel=1e-2)
    assert s["probe_loss_fraction"] == 0.0


def test_settled_base_matches_the_fixed_base_amplitude_curve(settled):
    # two fixed-base runs bracket the set-point; the base the loop settles at must be where the
    # fixed-base amplitude curve A(b) crosses A_r (linear interpolation between them)
    p, s = settled
    amps = []
    bases = (44.9e-9, 45.2e-9)
    for b in bases:
        q = dataclasses.replace(p, base=b)
        run = aj.make_run(q, dt=1e-9, periods=300, window=50, start="rest")
        amps.append(aj.summary(aj.simulate(q, aj.flat(0.0), run), q, run)["tones"][0]["amplitude_nm"])
    assert amps[0] < 45.0 < amps[1]
    b_star = np.interp(45.0, amps, np.array(bases) * 1e9)
    # the interpolation error over 0.3 nm and the lock-in ripple are both ~0.01 nm
    assert s["base_final_nm"] == pytest.approx(b_star, abs=0.05)


def test_loop_settings_are_validated():
    with pytest.raises(aj.ParameterError, match="setpoint"):
        make_control("pi", ki=1.0, setpoint=1.2)
    with pytest.raises(aj.ParameterError, match="estimator"):
        make_control("pi", ki=1.0, estimator="magic")
    with pytest.raises(aj.ParameterError, match="kd"):
        make_control("pi", ki=1.0, kd=1e-6)
