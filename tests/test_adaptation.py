"""Self-retuning gains (`afmjax.adaptation`): the schedule's bounds, its measured input, the
bumpless change of Kp, the fixed loop it leaves when off, and reproducibility with a key."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import afmjax as aj
from afmjax.adaptation import (
    bumpless_shift,
    detrended_rms,
    height_estimate,
    line_change,
    schedule_weight,
    scheduled,
    scheduled_gains,
)
from afmjax.raster import raster

NM = 1e-9
DT = 8e-9
V = 1e-3
PERIODS = 40.0
FLAT = dict(kp=0.5, ki=3e4, feedforward=True, ff_gain=0.7, ff_lead=5e-6)
TALL = dict(kp_tall=2.0, ki_tall=1.2e5, ff_gain_tall=0.1)


def _lines(heights):
    """One line per height: a step of that height at 60 nm, from -10 nm to 130 nm."""
    x = np.linspace(0.0, 120e-9, 241)
    lines = [aj.profile(x, np.where(x > 60 * NM, h * NM, 0.0), scan_speed=V, x_start=-10 * NM) for h in heights]
    return jax.tree.map(lambda *a: np.stack(a), *lines)


@pytest.fixture(scope="module")
def setup():
    p = aj.get_preset("tapping").params
    fixed, fixed_spec = aj.make_control("pi", setpoint=0.9, **FLAT)
    adaptive, spec = aj.make_control("pi", setpoint=0.9, **FLAT, adapt=True, **TALL, adapt_height=1.0 * NM)
    run = aj.make_run(p, dt=DT, periods=PERIODS, window=PERIODS, loop=spec, records=40)
    fixed_run = aj.make_run(p, dt=DT, periods=PERIODS, window=PERIODS, loop=fixed_spec, records=40)
    start = aj.engage(p, fixed, fixed_spec, dt=DT, height=0.0, periods=300)
    return p, fixed, fixed_run, adaptive, run, start


def test_detrended_rms_removes_the_fitted_line():
    # a tilted line (removed) plus a +-1 square wave: RMS 1 whatever the tilt and the offset
    n = 400
    t = np.linspace(-1.0, 1.0, n)
    wave = np.where(np.arange(n) % 20 < 10, 1.0, -1.0)
    assert float(detrended_rms(jnp.asarray(40.0 + 7.0 * t + wave))) == pytest.approx(1.0, rel=2e-3)
    # the amplitude error adds to the base: a tip pressed by e sat on a sample e higher
    h = height_estimate(jnp.asarray(40.0 + wave), jnp.asarray(45.0 - 0.5 * wave), 45.0)
    np.testing.assert_allclose(np.asarray(h), 40.0 + 1.5 * wave)


def test_line_change_is_the_rms_of_the_difference_about_its_line():
    # a step that moved: the difference is a pulse of height 2 over a fifth of the line, plus a
    # tilt and an offset (removed): its RMS about the fitted line, computed directly
    x = np.linspace(0.0, 1.0, 500)
    before = np.where(x > 0.4, 2.0, 0.0)
    after = np.where(x > 0.6, 2.0, 0.0) + 0.3 + 0.8 * x
    d = after - before
    t = np.linspace(-1.0, 1.0, x.size)
    fit = np.polyval(np.polyfit(t, d, 1), t)
    want = np.sqrt(np.mean((d - fit) ** 2))
    assert float(line_change(jnp.asarray(after), jnp.asarray(before))) == pytest.approx(want, rel=1e-4)
    # a line like the one before changes nothing, whatever its features
    assert float(line_change(jnp.asarray(before + 0.5), jnp.asarray(before))) == pytest.approx(0.0, abs=1e-6)


def test_schedule_stays_between_the_two_gain_sets():
    control, _ = aj.make_control("pi", setpoint=0.9, **FLAT, adapt=True, **TALL, adapt_height=2 * NM)
    scales = jnp.asarray(np.geomspace(1e-13, 1e-6, 200))
    theta = schedule_weight(control, scales)
    assert bool(jnp.all((theta >= 0) & (theta <= 1)))
    assert bool(jnp.all(jnp.diff(theta) >= 0))  # taller features, more of the tall set
    assert float(schedule_weight(control, 2 * NM)) == pytest.approx(0.5)
    kp, ki, ff = scheduled_gains(control, theta)
    for got, a, b in ((kp, 0.5, 2.0), (ki, 3e4, 1.2e5), (ff, 0.7, 0.1)):
        lo, hi = min(a, b), max(a, b)
        assert bool(jnp.all((got >= lo * (1 - 1e-6)) & (got <= hi * (1 + 1e-6))))
    assert float(scheduled_gains(control, 1.0)[0]) == pytest.approx(2.0)


def test_schedule_off_is_the_flat_set_exactly():
    control, _ = aj.make_control("pi", setpoint=0.9, **FLAT, adapt=True, **TALL, adapt_height=0.0)
    theta = schedule_weight(control, 50 * NM)
    assert float(theta) == 0.0
    out = scheduled(control, theta)
    assert (out.kp, out.ki, out.ff_gain) == (control.kp, control.ki, control.ff_gain)


def test_equal_sets_are_the_fixed_loop_at_any_weight():
    # grad-adapt starts with the tall set equal to the flat one: that start is the fixed loop
    same = dict(kp_tall=FLAT["kp"], ki_tall=3e4, ff_gain_tall=FLAT["ff_gain"])
    control, _ = aj.make_control("pi", setpoint=0.9, **FLAT, adapt=True, **same, adapt_height=2 * NM)
    control = dataclasses.replace(control, **{k: jnp.float32(getattr(control, k)) for k in ("kp", "ki", "ff_gain")})
    for theta in (0.0, 0.3, 0.999):
        kp, ki, ff = scheduled_gains(control, jnp.float32(theta))
        assert (float(kp), float(ki), float(ff)) == (float(control.kp), float(control.ki), float(control.ff_gain))


def test_bumpless_shift_keeps_the_output():
    # P term + integral before the change equals the same after it, with the shift in the integral
    kp_old, kp_new, e, i1 = 0.5, 2.0, 0.37, 12.0
    assert kp_old * e + i1 == pytest.approx(kp_new * e + i1 + bumpless_shift(kp_old, kp_new, e))


@pytest.mark.parametrize(
    "bad",
    [
        dict(kp_tall=-1.0),
        dict(adapt_height=-1e-9),
        dict(adapt_width=0.0),
        dict(kp_tall=0.0),  # Kp > 0 in the flat set: the blend is geometric
    ],
)
def test_bad_schedules_are_named(bad):
    kwargs = dict(FLAT, adapt=True, **TALL, adapt_height=1e-9) | bad
    with pytest.raises(aj.ParameterError, match=next(iter(bad))):
        aj.make_control("pi", **kwargs)


def test_tall_set_needs_adapt():
    with pytest.raises(aj.ParameterError, match="kp_tall"):
        aj.make_control("pi", kp=1.0, ki=1e4, kp_tall=2.0)
    with pytest.raises(aj.ParameterError, match="adapt"):
        aj.make_control("hybrid", kp=1.0, ki=1e4, kp2=1.0, ki2=1e4, adapt=True, adapt_height=1e-9)


def test_off_schedule_is_the_fixed_loop_bit_for_bit(setup):
    p, fixed, fixed_run, adaptive, run, start = setup
    lines = _lines([0.0, 3.0, 3.0])
    # the gains as float32 values, as the tuners pass them (a gain given as a Python number is
    # converted to the loop's units in double precision, one the schedule returns in float32)
    as32 = {n: jnp.float32(getattr(fixed, n)) for n in ("kp", "ki", "ff_gain")}
    off = dataclasses.replace(adaptive, adapt_height=0.0, **as32)
    a = raster(p, lines, run, start, off)
    b = raster(p, lines, fixed_run, start, dataclasses.replace(fixed, **as32))
    np.testing.assert_array_equal(np.asarray(a.trace.base), np.asarray(b.trace.base))
    np.testing.assert_array_equal(np.asarray(a.state), np.asarray(b.state))
    assert np.all(np.asarray(a.schedule)[:, 0] == 0.0)


def test_schedule_reads_the_last_scan_records_only(setup):
    p, _, _, adaptive, run, start = setup
    r = raster(p, _lines([0.0, 3.0, 3.0, 0.0]), run, start, adaptive)
    sched = np.asarray(r.schedule)
    assert sched.shape == (8, 4)
    # the flat set until a scan has one in its direction to compare with
    for k in range(3):
        np.testing.assert_array_equal(sched[k], [0.0, 0.5, np.float32(3e4), np.float32(0.7)])
    setpoint = aj.setpoint_nm(p, adaptive)
    h = [height_estimate(r.trace.base[k], r.trace.estimate[k], setpoint) for k in range(8)]
    for k in range(3, 8):
        # the gains of scan k from the base and the loop's estimate that scans k - 1 and k - 3
        # (the one before in its direction) recorded: the sample's height (which the trace
        # also records) is no input
        theta = schedule_weight(adaptive, line_change(h[k - 1], h[k - 3]) * 1e-9)
        want = [theta, *scheduled_gains(adaptive, theta)]
        np.testing.assert_allclose(sched[k], np.asarray(want, dtype=float), rtol=1e-5)
    # the step appearing (scans 2, 3) and leaving (scan 6) move the schedule to the tall set;
    # the line like the one before (scan 4) back towards the flat one
    assert sched[3, 0] > 0.5 and sched[4, 0] > 0.5 and sched[7, 0] > 0.5 and sched[5, 0] < sched[4, 0]
    assert np.all((sched[:, 1] >= 0.5 * (1 - 1e-6)) & (sched[:, 1] <= 2.0 * (1 + 1e-6)))


def test_a_gain_change_does_not_move_the_base(setup):
    # across every scan boundary the base moves no more than between records inside a scan,
    # though Kp changes there by up to 4x (a change without the shift moves it by dKp e)
    p, _, _, adaptive, run, start = setup
    r = raster(p, _lines([0.0, 3.0, 3.0, 0.0]), run, start, adaptive)
    base = np.asarray(r.trace.base)
    inside = np.max(np.abs(np.diff(base[:, 5:], axis=1)))
    across = np.abs(base[1:, 0] - base[:-1, -1])
    assert np.max(across) <= 1.5 * inside


def test_fixed_key_same_schedule(setup):
    p, _, _, adaptive, run, start = setup
    noisy = aj.replace(p, temperature=300.0, detector_noise=1e-13)
    spec = run.loop
    nrun = aj.make_run(noisy, dt=DT, periods=PERIODS, window=PERIODS, loop=spec, records=40)
    lines = _lines([0.0, 3.0])
    one = raster(noisy, lines, nrun, start, adaptive, key=jax.random.key(3))
    two = raster(noisy, lines, nrun, start, adaptive, key=jax.random.key(3))
    other = raster(noisy, lines, nrun, start, adaptive, key=jax.random.key(4))
    np.testing.assert_array_equal(np.asarray(one.schedule), np.asarray(two.schedule))
    np.testing.assert_array_equal(np.asarray(one.trace.base), np.asarray(two.trace.base))
    assert not np.array_equal(np.asarray(one.schedule[1:, 0]), np.asarray(other.schedule[1:, 0]))


def test_loop_file_keeps_the_schedule(tmp_path, setup):
    p, _, _, adaptive, run, _ = setup
    path = str(tmp_path / "adaptive.toml")
    aj.write_loop(path, adaptive, run.loop, preset="tapping")
    loop = aj.read_loop(path)
    assert loop.loop["adapt"] is True
    _, control, spec = aj.loopfile.loop_instrument(loop, p)
    assert spec.adapt and spec == run.loop
    for name in ("kp_tall", "ki_tall", "ff_gain_tall", "adapt_height", "adapt_width"):
        assert getattr(control, name) == pytest.approx(float(getattr(adaptive, name)))


def test_cli_images_and_prints_a_self_retuning_loop(tmp_path, capsys):
    import json

    from afmjax.cli import main

    control, spec = aj.make_control("pi", setpoint=0.9, **FLAT, adapt=True, **TALL, adapt_height=0.5 * NM)
    path = str(tmp_path / "adaptive.toml")
    aj.write_loop(path, control, spec, preset="tapping")
    small = ["--sample", "mixed", "--size-um", "0.05", "--lines", "3", "--pixels", "4", "--warm-periods", "50"]
    small += ["--lead-periods", "10", "--scan-speed-um-s", "50", "--quiet"]
    assert main(["image", "--loop", path, *small, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    sched = out["schedule"]
    assert len(sched["theta"]) == 6 and sched["theta"][0] == 0.0  # trace and retrace of 3 lines, flat set first
    assert all(0.5 * (1 - 1e-6) <= kp <= 2.0 * (1 + 1e-6) for kp in sched["kp"])
    assert main(["image", "--loop", path, *small, "--order", "independent"]) == 2
    assert "sequential" in capsys.readouterr().err
    assert main(["loop", path]) == 0
    text = capsys.readouterr().out
    assert "self-retuning" in text and text.count("Kp") >= 2
