"""The loop wired into the scan: a lock-in PI loop on `tapping` over a flat sample."""

import dataclasses

import numpy as np
import pytest

import afmjax as aj
from afmjax.loop import loop_size, make_control

B0 = 45e-9  # the loop starts at b = A_r above the flat sample at 0


@pytest.fixture(scope="module")
def settled():
    p = aj.replace(aj.get_preset("tapping").params, base=B0)
    control, spec = make_control(
        "pi", ki=2e4, setpoint=0.9, estimator="lockin", lockin_bandwidth=20e3, b_min=0.0, b_max=200e-9
    )
    run = aj.make_run(p, dt=1e-9, periods=300, window=50, start="free", loop=spec)
    return p, aj.summary(aj.simulate(p, aj.flat(0.0), run, control=control), p, run, control=control)


def test_lockin_pi_loop_holds_the_setpoint(settled):
    p, s = settled
    # the loop's own estimate and the window's first harmonic both sit at A_r = 45 nm
    assert s["amplitude_estimate_final_nm"] == pytest.approx(45.0, rel=1e-2)
    assert s["tones"][0]["amplitude_nm"] == pytest.approx(45.0, rel=1e-2)
    assert s["probe_loss_fraction"] == 0.0
    # the free start begins inside the sample (b < A_f): a transient, settled (2 % band) well
    # before the 50-period window (measured 0.62 ms of the 1.05 ms run)
    assert 0.0 < s["settling_time_s"] < 250 / float(p.f[0])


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
    # at grazing the amplitude follows b - sigma: static plant gain 1
    slope = (amps[1] - amps[0]) / ((bases[1] - bases[0]) * 1e9)
    assert slope == pytest.approx(1.0, abs=0.05)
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


def _warm_state(p):
    control, spec = make_control(
        "pi", ki=2e4, setpoint=0.9, estimator="lockin", lockin_bandwidth=20e3, b_min=0.0, b_max=500e-9
    )
    # 600 periods: the loop's slowest mode (the 1/Ki = 50 us integrator behind the 112 us
    # amplitude lag) is then settled to ~1e-4 nm in float32 and float64 alike
    run = aj.make_run(p, dt=1e-9, periods=600, window=20, start="free", loop=spec)
    state = aj.simulate(p, aj.flat(0.0), run, control=control).state
    return state, float(state[-loop_size(spec)])  # the base [nm]: the loop's first slot


def _with_feedback_slot(state):
    """The warm (lock-in PI) state laid out for a loop with feedforward: the controller's own
    output, equal to the base, in the slot after the probe-lost flag (`afmjax.loop`)."""
    from afmjax.controllers import STATE

    _, spec = make_control("pi", ki=2e4, estimator="lockin")
    start = state.shape[0] - loop_size(spec)
    at = start + STATE + 1
    return np.concatenate([state[:at], state[start : start + 1], state[at:]])


def _base_error(p, warm, surface, periods, form, **gains):
    """Mean over the last sixth of (b_warm - (b - sigma)): the amplitude error the base shows.

    At grazing the amplitude follows b - sigma with gain 1, so this is e = A_r - A without the
    lock-in's 2w ripple, which record-end samples would alias into a bias."""
    y0, b_warm = warm
    control, spec = make_control(
        form, setpoint=0.9, estimator="lockin", lockin_bandwidth=20e3, b_min=0.0, b_max=500e-9, **gains
    )
    run = aj.make_run(p, dt=1e-9, periods=periods, window=periods / 6, loop=spec)
    tr = aj.simulate(p, surface, run, control=control, initial=y0).trace
    base, sigma = np.asarray(tr.base), np.asarray(tr.sample)
    last = slice(-len(base) // 6, None)
    return float(np.mean(b_warm - (base[last] - sigma[last])))


@pytest.mark.slow  # ~20-40 s on 2 cores: run with -m slow (CI runs both)
def test_pi_lags_a_ramp_by_rate_over_ki_and_pii_removes_the_lag(settled):
    # a type-1 loop with static plant gain 1 follows a ramp sigma = rho t with e = rho / Ki; the
    # double integrator makes it type 2. 10 nm over 600 periods (2.1 ms): rho = 4.75 um/s.
    p, _ = settled
    warm = _warm_state(p)
    periods = 600
    duration = periods / float(p.f[0])
    ramp = aj.ramp(0.0, 10e-9, 0.0, 1e-6, scan_speed=1e-6 / duration)
    rho_nm_s = 10.0 / duration
    e_pi = _base_error(p, warm, ramp, periods, "pi", ki=2e4)
    assert e_pi == pytest.approx(rho_nm_s / 2e4, rel=0.05)  # measured 0.2366 nm, predicted 0.2375
    e_pii = _base_error(p, warm, ramp, periods, "pii", ki=2e4, kii=1e8)
    assert abs(e_pii) < 0.1 * e_pi  # measured 0.0003 nm


def test_pi_tracks_a_height_step_without_steady_error(settled):
    # a sharp 5 nm step a ninth into the run. The tip is carried onto the step, the amplitude
    # collapses, the base overshoots into probe loss and comes back (measured: ~2 ms); after that
    # the measured topography b - A_r has risen by the step height.
    p, _ = settled
    warm = _warm_state(p)
    periods = 900
    duration = periods / float(p.f[0])
    step = aj.step(0.0, 5e-9, 1e-6 / 9, 0.0, scan_speed=1e-6 / duration)
    assert abs(_base_error(p, warm, step, periods, "pi", ki=2e4)) < 0.02  # nm; measured 0.0005


def _contact_regained_after(p, warm, surface, periods, t_step_us, form, **gains):
    control, spec = make_control(
        form, setpoint=0.9, estimator="lockin", lockin_bandwidth=20e3, b_min=-500e-9, b_max=500e-9, **gains
    )
    run = aj.make_run(p, dt=1e-9, periods=periods, window=periods / 6, loop=spec)
    impacts = np.asarray(aj.simulate(p, surface, run, control=control, initial=warm[0]).trace.impacts)
    t_us = np.arange(1, len(impacts) + 1) * run.record_every * run.dt * 1e6
    hits = t_us[(t_us > t_step_us) & (impacts > 0)]
    return hits[0] - t_step_us


@pytest.mark.slow  # ~20-40 s on 2 cores: run with -m slow (CI runs both)
def test_hybrid_pid_regains_contact_faster_after_a_downward_step(settled):
    # the sample drops 20 nm: the tip swings free (probe loss) until the base comes down. The
    # hybrid loop switches to a 10x integral gain while the amplitude is near the free one.
    p, _ = settled
    warm = _warm_state(p)
    periods = 300
    duration_us = periods / float(p.f[0]) * 1e6
    down = aj.step(0.0, -20e-9, 1e-6 / 6, 0.0, scan_speed=1e-6 / (duration_us * 1e-6))
    plain = _contact_regained_after(p, warm, down, periods, duration_us / 6, "pi", ki=2e4)
    hybrid = _contact_regained_after(p, warm, down, periods, duration_us / 6, "hybrid", ki=2e4, ki2=2e5)
    # measured: 326 us (PI) and 176 us (hybrid); the rest is the amplitude's own rise time
    # (2Q/w = 112 us) before the loss is seen
    assert hybrid < 0.7 * plain


@pytest.mark.parametrize("feedforward", [False, True])
def test_hybrid_switch_moves_the_base_without_a_jump(settled, feedforward):
    # the sample drops 20 nm: the amplitude rises past the loss threshold A_r + 0.5 (A_f - A_r),
    # the hybrid switches from Kp 1 to Kp 20, and back when contact returns. Kp e outside the
    # integral would jump the base by (20 - 1) x 2.5 nm = 47 nm at the first switch. With
    # feedforward the base adds a profile (here a 2 nm sine over the run, moving < 0.002 nm per
    # record) outside the controller, so the switch stays as bumpless
    p, _ = settled
    warm = _warm_state(p)
    periods = 240
    duration = periods / float(p.f[0])
    down = aj.step(0.0, -20e-9, 1e-6 / 12, 0.0, scan_speed=1e-6 / duration)
    control, spec = make_control(
        "hybrid",
        kp=1.0,
        ki=2e4,
        kp2=20.0,
        ki2=2e4,
        setpoint=0.9,
        estimator="lockin",
        lockin_bandwidth=20e3,
        b_min=-500e-9,
        b_max=500e-9,
        feedforward=feedforward,
    )
    run = aj.make_run(p, dt=1e-9, periods=periods, window=periods, loop=spec, records=periods * 40)
    initial, profile = warm[0], None
    if feedforward:
        from afmjax.feedforward import Profile

        initial = _with_feedback_slot(warm[0])
        grid = np.linspace(0.0, duration, 50)
        profile = Profile(2e-9 * np.sin(2 * np.pi * grid / duration), 0.0, float(grid[1]))
    trace = aj.simulate(p, down, run, control=control, initial=initial, feedforward=profile).trace
    estimate, base = np.asarray(trace.estimate), np.asarray(trace.base)
    assert estimate.max() > 45.0 + 2.5  # the probe was lost: the switch happened
    # between records (88 steps) the base moves by Kp2 times the change of e plus Ki e dt: at the
    # amplitude's ~5 nm / 112 us rise that is < 0.3 nm; the jump would be 47 nm
    assert np.max(np.abs(np.diff(base))) < 1.0


def test_controller_sample_period_holds_the_base_between_samples():
    p = aj.replace(aj.get_preset("tapping").params, base=B0)
    control, spec = make_control("pi", ki=2e4, setpoint=0.9, estimator="lockin", every=10)
    run = aj.make_run(p, dt=1e-9, periods=0.1, window=0.1, start="free", loop=spec, records=10**6)
    base = np.asarray(aj.simulate(p, aj.flat(0.0), run, control=control).trace.base)
    assert run.record_every == 1
    # trace row i holds the base after step i + 1, which the loop set from the sample at t_i:
    # the base moves only after samples at t_n with n a multiple of 10
    changes = np.nonzero(np.diff(base))[0] + 1
    assert len(changes) > 10 and np.all(changes % 10 == 0)


def test_piezo_step_response_is_the_second_order_one():
    from afmjax.loop import piezo_step

    w, zeta, dt = 1.0, 0.5, 1e-3
    b, rate, out = 0.0, 0.0, []
    for _ in range(10_000):
        b, rate = piezo_step(b, rate, 1.0, w, zeta, dt)
        out.append(float(b))
    t = np.arange(1, 10_001) * dt
    wd = w * np.sqrt(1 - zeta**2)
    exact = 1 - np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))
    # kick-drift with the mid-step damping: O(w dt) = 1e-3 at worst here (the start)
    np.testing.assert_allclose(out, exact, atol=1e-3)


def test_loop_through_a_piezo_holds_the_setpoint():
    p = aj.replace(aj.get_preset("tapping").params, base=B0)
    control, spec = make_control(
        "pi",
        ki=2e4,
        setpoint=0.9,
        estimator="lockin",
        piezo_frequency=100e3,
        piezo_damping=0.7,
        b_min=0.0,
        b_max=200e-9,
    )
    assert spec.piezo
    run = aj.make_run(p, dt=1e-9, periods=300, window=50, start="free", loop=spec)
    s = aj.summary(aj.simulate(p, aj.flat(0.0), run, control=control), p, run, control=control)
    assert s["amplitude_estimate_final_nm"] == pytest.approx(45.0, rel=1e-2)
    assert s["tones"][0]["amplitude_nm"] == pytest.approx(45.0, rel=1e-2)


def _after_tall_feature(anti_windup):
    """Tapping at 8 ns steps (amplitude within 1e-5 of 1 ns), lock-in PI with the actuator's
    retract limit at 55 nm: a 20 nm feature for 1 ms needs b = 65 nm, so the loop saturates
    with the tip pressed (e > 0 winds the integrator up). Returns (t [ms], base, estimate)
    after the feature ends at 1.2 ms."""
    p = aj.get_preset("tapping").params
    nm, um, dt = 1e-9, 1e-6, 8e-9
    control, spec = make_control(
        "pi",
        ki=5e3,
        setpoint=0.9,
        estimator="lockin",
        lockin_bandwidth=20e3,
        b_min=-100 * nm,
        b_max=55 * nm,
        anti_windup=anti_windup,
    )
    warm_run = aj.make_run(p, dt=dt, periods=800, window=1, start="free", loop=spec, records=1)
    warm = aj.simulate(p, aj.flat(0.0), warm_run, control=control)
    x = np.array([0, 0.2, 0.2001, 1.2, 1.2001, 4.0]) * um
    feature = aj.profile(x, np.array([0, 0, 20, 20, 0, 0]) * nm, scan_speed=1e-3)  # 1 um per ms
    run = aj.make_run(p, dt=dt, periods=4e-3 * float(p.f[0]), window=1, loop=spec, records=2000)
    tr = aj.simulate(p, feature, run, control=control, initial=warm.state).trace
    base, estimate = np.asarray(tr.base, dtype=float), np.asarray(tr.estimate, dtype=float)
    t_ms = np.arange(1, len(base) + 1) * run.record_every * dt * 1e3
    assert base[t_ms < 1.2].max() == pytest.approx(55.0)  # saturated during the feature
    after = t_ms > 1.2
    return t_ms[after] - 1.2, base[after], estimate[after]


@pytest.mark.slow  # ~20-40 s on 2 cores: run with -m slow (CI runs both)
def test_anti_windup_on_the_afm_recovers_after_a_saturated_retract():
    def recovered(t, estimate):  # time until the estimate stays within 2 % of A_r = 45 nm
        off = np.nonzero(np.abs(estimate - 45.0) > 0.9)[0]
        return t[off[-1]] if off.size else 0.0

    t, b_aw, a_aw = _after_tall_feature(True)
    _, b_no, a_no = _after_tall_feature(False)
    # with anti-windup the base leaves the limit as soon as the sample drops: measured 0.86 ms
    # to recover (the amplitude's own rise, 2Q/w = 0.11 ms, plus the PI's ~1/Ki)
    assert recovered(t, a_aw) < 1.2
    # without, the wound-up integrator (~Ki x 10 nm x 1 ms = 50 nm) pins the base at the retract
    # limit with the tip off the sample (A at A_f = 50 nm) for the rest of the run: the overshoot
    assert np.all(b_no == pytest.approx(55.0)) and np.mean(a_no > 47.5) > 0.8
    assert recovered(t, a_no) > 2.5


def test_reference_detector_measures_without_touching_the_loop():
    # a second, fixed 20 kHz lock-in that only the error sums read: with the loop's own lock-in at
    # the same settings both see the same error (same input, same filter), the motion is
    # unchanged bit for bit; with a 5 kHz loop lock-in, whose smoothed estimate hides part of the
    # error, the reference reads more (measured: 2.8e-3 against 2.1e-3 nm^2 s over 200 periods)
    from tuning.objective import loop_sums

    p = aj.replace(aj.get_preset("tapping").params, base=B0)
    sums, bases = {}, {}
    for reference in (False, True):
        for bw in (20e3, 5e3):
            c, spec = make_control("pi", kp=3.0, ki=2e4, lockin_bandwidth=bw, reference=reference)
            run = aj.make_run(p, dt=8e-9, periods=200, window=100, start="free", loop=spec, observe="loop", records=50)
            r = aj.simulate(p, aj.flat(0.0), run, control=c)
            sums[reference, bw], bases[reference, bw] = np.asarray(loop_sums(r, p)), np.asarray(r.trace.base)
    for bw in (20e3, 5e3):
        np.testing.assert_array_equal(bases[True, bw], bases[False, bw])
    assert sums[True, 20e3][0] == pytest.approx(sums[False, 20e3][0], rel=1e-5)  # Kahan sums of equal terms
    assert sums[True, 5e3][0] > 1.2 * sums[False, 5e3][0]


def test_simulate_engaged_starts_at_the_setpoint_on_the_first_height():
    """`simulate_engaged` is `engaged_state` then `simulate`: the same numbers bit for bit, and the
    run starts engaged, its amplitude estimate already at A_r over a sample 3 nm up."""
    p = aj.replace(aj.get_preset("tapping").params, base=B0)
    control, spec = make_control("pi", ki=2e4, estimator="lockin")
    run = aj.make_run(p, dt=8e-9, periods=20, window=10, loop=spec)
    surface = aj.flat(3e-9)
    result = aj.simulate_engaged(p, surface, run, control)
    again = aj.simulate(p, surface, run, initial=aj.engaged_state(p, control, surface, run), control=control)
    assert np.array_equal(np.asarray(result.state), np.asarray(again.state))
    setpoint = float(aj.setpoint_nm(p, control))
    assert np.asarray(result.trace.estimate)[0] == pytest.approx(setpoint, rel=1e-2)
    with pytest.raises(aj.ParameterError):
        aj.engaged_state(p, control, surface, aj.make_run(p, dt=8e-9, periods=20, window=10))
