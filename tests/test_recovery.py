"""Probe-loss recovery: the lost set's integral gain from the scan's own numbers, and what it changes."""

import json

import numpy as np
import pytest

import afmjax as aj
from afmjax.cli.app import main
from afmjax.imaging import NM, Sample, scan_image
from afmjax.recovery import falling_slope, recovery_ki, with_recovery

TAPPING = aj.get_preset("tapping")


def _loop(**kw):
    return aj.make_control("pi", kp=2.3, ki=1.46e4, setpoint=0.9, **kw)


def test_recovery_ki_lowers_the_base_at_the_falling_rate_from_the_lost_states_smallest_error():
    control, _ = _loop()
    # tapping: A_f 50 nm, A_r 45 nm; lost above 47.5 nm, found again below 46.25 nm: while lost
    # the error is at least 1.25 nm, and 250 um/s down a slope of 2 is 5e-4 m/s
    assert aj.free_amplitude_nm(TAPPING.params, control) == pytest.approx(50.0, rel=1e-6)
    ki = recovery_ki(TAPPING.params, control, speed=250e-6, slope=2.0)
    assert ki == pytest.approx(5e-4 / 1.25e-9, rel=1e-6)
    # a higher loss threshold leaves a larger smallest error: the gain scales as its inverse
    wide, _ = aj.make_control("hybrid", kp=2.3, ki=1.46e4, kp2=2.3, ki2=1.46e4, loss_ratio=0.8)
    assert recovery_ki(TAPPING.params, wide, speed=250e-6, slope=2.0) == pytest.approx(ki * 0.5 / 0.8, rel=1e-6)
    for bad in (dict(speed=0.0, slope=1.0), dict(speed=1e-4, slope=-1.0), dict(speed=float("nan"), slope=1.0)):
        with pytest.raises(aj.ParameterError):
            recovery_ki(TAPPING.params, control, **bad)


def test_falling_slope_is_the_quantile_of_the_lines_slopes():
    size = 0.2e-6
    ramp = Sample("ramp", size, lambda x, y: 0.3 * x + 0.0 * y)
    assert falling_slope(ramp, 4) == pytest.approx(0.3, rel=1e-9)
    # a 10 nm step 10 nm wide on every line: 1 % of each line falls at slope 1, the rest is flat
    step = Sample("step", size, lambda x, y: 10 * NM * np.clip((x - 0.1e-6) / 10e-9, 0.0, 1.0) + 0.0 * y)
    assert falling_slope(step, 2, quantile=0.999) == pytest.approx(1.0, rel=1e-6)
    assert falling_slope(step, 2, quantile=0.9) == 0.0
    with pytest.raises(aj.ParameterError):
        falling_slope(step, 0)


def test_with_recovery_makes_the_hybrid_whose_lost_set_is_the_loops_own_with_the_larger_ki():
    control, spec = _loop(feedforward=True, ff_gain=0.5, ff_lead=3e-5, ff_bandwidth=2e4)
    rc, rs = with_recovery(control, spec, 4e5)
    assert rs.form == "hybrid" and rs.feedforward and rs.estimator == spec.estimator
    assert (rc.kp2, rc.ki2, rc.kii2, rc.kd2) == (control.kp, 4e5, control.kii, control.kd)
    assert (rc.kp, rc.ki, rc.ff_gain) == (control.kp, control.ki, control.ff_gain)
    assert with_recovery(control, spec, 1.0)[0].ki2 == control.ki  # never below its own
    hybrid = aj.make_control("hybrid", kp=1.0, ki=1e4, kp2=2.0, ki2=2e4)
    p = aj.make_control("p", kp=1.0)
    adapt = aj.make_control("pi", kp=1.0, ki=1e4, adapt=True, feedforward=True)
    for c, s in (hybrid, p, adapt):
        with pytest.raises(aj.ParameterError, match="recovery"):
            with_recovery(c, s, 4e5)


def test_recovery_keeps_a_gentle_loop_on_a_steep_fall():
    # a 40 nm plateau ending in a fall of slope 1 on every line, scanned at 250 um/s by a loop
    # whose Ki (1.46e4 /s) lowers the base at most 7e-5 m/s while the error is capped (5 nm):
    # the fall runs at 2.5e-4 m/s, so the tip leaves the sample until the fall ends
    size = 0.25e-6
    plateau = Sample("plateau", size, lambda x, y: 40 * NM * np.clip((0.2e-6 - x) / 40e-9, 0.0, 1.0) + 0.0 * y)
    params = aj.replace(TAPPING.params, base=TAPPING.base_height)
    control, spec = _loop()
    opts = dict(dt=8e-9, scan_speed=250e-6, lines=2, pixels=16, warm_periods=400, order="independent")
    plain = scan_image(params, plateau, control, spec, **opts)
    slope = falling_slope(plateau, 2)
    rc, rs = with_recovery(control, spec, recovery_ki(params, control, speed=250e-6, slope=slope))
    recovered = scan_image(params, plateau, rc, rs, **opts)
    # measured: off the sample 20 % of the run plain, 4.7 % recovered (RMSE 10.7 and 7.6 nm)
    assert plain.probe_loss_fraction > 0.1
    assert recovered.probe_loss_fraction < 0.5 * plain.probe_loss_fraction
    assert recovered.topography_rmse_nm < plain.topography_rmse_nm


def test_cli_recover_names_the_flag_and_reports_the_lost_set(capsys):
    assert main(["image", "--recover", "-1", "--quiet"]) == 2
    assert "--recover" in capsys.readouterr().err
    assert main(["image", "--recover", "auto", "--controller", "p", "--kp", "1", "--ki", "0", "--quiet"]) == 2
    assert "integral" in capsys.readouterr().err
    common = ["image", "--sample", "steps", "--size-um", "0.1", "--lines", "2", "--pixels", "8", "--order"]
    assert main(common + ["independent", "--scan-speed-um-s", "50", "--recover", "0.5", "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["controller"] == "hybrid" and out["recovery"]["falling_slope"] == 0.5
    control, _ = aj.make_control("pi", kp=3.0, ki=6.6e4)  # the image's default loop
    want = recovery_ki(TAPPING.params, control, speed=50e-6, slope=0.5)
    assert out["recovery"]["ki_lost_per_s"] == pytest.approx(max(want, 6.6e4), rel=1e-6)
