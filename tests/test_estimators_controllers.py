"""Estimators on a pure sinusoid and the eq. 2.3 controllers on a linear plant (known answers)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import afmjax as aj
from afmjax import controllers, estimators


def _sinusoid(A, phi, f, dt, n):
    t = np.arange(n) * dt
    th = 2 * np.pi * f * t
    return np.stack([A * np.sin(th + phi), np.cos(th), np.sin(th)], axis=1)


def _run_estimator(est, signal):
    def body(state, row):
        x = estimators.EstimatorInputs(row[0], 0.0, 0.0, row[1], row[2])
        return est.update(state, x)

    _, (amp, phase) = jax.lax.scan(body, est.init(jnp.float64), jnp.asarray(signal))
    return np.asarray(amp), np.asarray(phase)


@pytest.mark.parametrize("phi", [-math.pi / 2, 0.3])
def test_lockin_reads_a_pure_sinusoid(phi):
    f, dt = 1.0, 1e-3  # 1000 samples per period
    amp, phase = _run_estimator(
        estimators.lockin(bandwidth=f / 20, dt=dt, order=2), _sinusoid(3.0, phi, f, dt, 200_000)
    )
    # after 200 periods (~60 filter time constants) the transient is gone; the 2w ripple left
    # by two stages at f/20 is (1/40)^2 = 6e-4 of A/2 in each channel
    assert amp[-1] == pytest.approx(3.0, rel=1e-3)
    assert phase[-1] == pytest.approx(phi, abs=1e-3)


def test_peak_holds_half_peak_to_peak():
    f, dt = 1.0, 1e-2  # 100 samples per period: sampling misses the peak by at most (w dt)^2/8
    amp, _ = _run_estimator(estimators.peak(), _sinusoid(2.0, 0.7, f, dt, 2000))
    assert amp[-1] == pytest.approx(2.0, rel=(2 * np.pi * f * dt) ** 2 / 8 + 1e-9)
    assert amp[50] == 0.0  # nothing is held before the first full period


def _harmonic_signal(A, phi, samples_per_period, periods):
    n = np.arange(int(round(samples_per_period * periods)))
    th = 2 * np.pi * n / samples_per_period
    # the tone, a static offset and two harmonics: a tapping orbit's distortion
    z = A * np.sin(th + phi) + 0.4 + 0.8 * np.sin(2 * th + 0.3) + 0.5 * np.cos(3 * th)
    return np.stack([z, np.cos(th), np.sin(th)], axis=1)


@pytest.mark.parametrize("phi", [-math.pi / 2, 0.3])
def test_sync_reads_a_tone_exactly_after_one_period(phi):
    n = 64  # a whole number of samples per period: the window's sums are exact (discrete orthogonality)
    amp, phase = _run_estimator(estimators.sync(), _harmonic_signal(3.0, phi, n, 3))
    assert np.all(amp[:n] == 0.0)  # nothing is held before the first whole period
    # the dump lands on the first sample of the next period, or one later where the rounding of
    # sin(2 pi) is negative; from then on: the tone's amplitude and phase, harmonics and offset gone
    held = slice(n + 2, None)
    np.testing.assert_allclose(amp[held], 3.0, rtol=1e-12)
    np.testing.assert_allclose(phase[held], phi, atol=1e-12)


def _whole_sample_windows(signal):
    """Amplitudes of the plain means over the samples between phase wraps (numpy, for contrast)."""
    z, c, s = signal.T
    edges = np.flatnonzero((s[:-1] < 0) & (s[1:] >= 0) & (c[1:] > 0)) + 1
    return np.array(
        [
            2 * np.hypot(np.mean(z[a:b] * s[a:b]), np.mean(z[a:b] * c[a:b]))
            for a, b in zip(edges[:-1], edges[1:], strict=True)
        ]
    )


@pytest.mark.parametrize("n", [63.37, 439.3])
def test_sync_window_spans_a_period_between_samples(n):
    # a period that is not a whole number of samples: the edge falls inside a step, and the shared
    # edge sample keeps the window at one period. Left: the rectangle rule's error on a window
    # whose ends are off the grid, O(1/n^2); a window of whole samples errs by O(1/n) (measured
    # 3.5e-3 of A at n = 63.4 and 5e-4 at 439)
    signal = _harmonic_signal(3.0, 0.7, n, 6)
    amp, _ = _run_estimator(estimators.sync(), signal)
    err = np.max(np.abs(amp[int(2 * n) :] / 3.0 - 1.0))
    plain = np.max(np.abs(_whole_sample_windows(signal) / 3.0 - 1.0))
    assert err < 0.2 * plain
    # measured: err n^2 = 2.36 (n = 63.4), 2.12 (439), 2.12 (1001): the bound is 1.5x the largest
    assert err < 3.5 / n**2


def test_ideal_is_base_minus_sample():
    est = estimators.ideal()
    _, (a, _) = est.update(est.init(jnp.float64), estimators.EstimatorInputs(0.0, 45.0, 6.0, 1.0, 0.0))
    assert float(a) == 39.0


def _closed_loop(
    gains, *, sigma, tau=1.0, setpoint=1.0, offset=1.0, limits=(-math.inf, math.inf), aw=True, dt=1e-3, n=40_000
):
    """A first-order lag A' = (b - sigma - A)/tau (unit gain: the AFM amplitude follows b - sigma
    with the amplitude time constant) under the controller; returns the error history."""
    ctl = controllers.pid(setpoint=setpoint, offset=offset, limits=limits, anti_windup=aw)
    a = jnp.exp(-dt / tau)
    sig = jnp.asarray(sigma(np.arange(n) * dt))

    def body(carry, s):
        state, A, b = carry
        A = b - s + (A - (b - s)) * a  # exact for b held over the step
        state, b = ctl.update(state, gains, A, dt)
        return (state, A, b), (setpoint - A, b)

    A0 = offset - float(sig[0])
    _, (e, b) = jax.lax.scan(body, (ctl.init(A0, jnp.float64), jnp.float64(A0), jnp.float64(offset)), sig)
    return np.asarray(e), np.asarray(b)


def test_p_control_leaves_the_textbook_offset():
    # e_ss = (A_r - b0 + sigma) / (1 + Kp) for a unit-gain plant
    e, _ = _closed_loop(controllers.gains_for("p", kp=3.0), sigma=lambda t: 0.5 + 0 * t)
    assert e[-1] == pytest.approx(0.5 / 4.0, rel=1e-6)


def test_pi_removes_step_error_and_lags_a_ramp_pii_does_not():
    step = lambda t: np.where(t > 1.0, 0.5, 0.0)  # noqa: E731
    e_pi, _ = _closed_loop(controllers.gains_for("pi", kp=1.0, ki=2.0), sigma=step)
    assert abs(e_pi[-1]) < 1e-6
    rho = 0.05
    ramp = lambda t: rho * t  # noqa: E731
    e_pi, _ = _closed_loop(controllers.gains_for("pi", kp=1.0, ki=2.0), sigma=ramp)
    assert e_pi[-1] == pytest.approx(rho / 2.0, rel=1e-3)  # type-1 loop: e_ss = rate / Ki
    e_pii, _ = _closed_loop(controllers.gains_for("pii", kp=2.0, ki=2.0, kii=0.5), sigma=ramp, n=80_000)
    assert abs(e_pii[-1]) < 1e-3 * rho / 2.0


def test_anti_windup_shortens_the_recovery_after_saturation():
    # the sample drops 3 units for 10 time constants: the loop wants b = -2, below the actuator's
    # lower limit 0, and saturates. Without anti-windup the integrator keeps winding down, so when
    # the sample returns the base stays pinned at 0 (amplitude 0, tip pressed) until it unwinds.
    dip = lambda t: np.where((t > 2.0) & (t < 12.0), -3.0, 0.0)  # noqa: E731
    gains = controllers.gains_for("pi", kp=0.5, ki=2.0)
    e_aw, b_aw = _closed_loop(gains, sigma=dip, limits=(0.0, 2.0), aw=True, n=30_000)
    e_no, b_no = _closed_loop(gains, sigma=dip, limits=(0.0, 2.0), aw=False, n=30_000)
    assert b_no.min() == 0.0 and b_aw.min() == 0.0  # both saturate
    dt, back = 1e-3, 12_000

    def recovery(e):  # time after the sample returns until |e| stays below 5 % of A_r
        late = np.abs(e[back:]) > 0.05
        return (np.nonzero(late)[0].max() + 1) * dt

    # measured: 3.4 time constants with anti-windup; without, still off by more than 5 % when the
    # run ends 18 time constants later
    assert recovery(e_aw) < 0.5 * recovery(e_no)


def test_gain_patterns_are_checked():
    with pytest.raises(aj.ParameterError, match="kd"):
        controllers.gains_for("pi", kp=1.0, kd=0.1)
    with pytest.raises(aj.ParameterError, match="controller"):
        controllers.gains_for("pidd", kp=1.0)


def test_transfer_makes_a_gain_switch_bumpless():
    # e = 0.5 held, the measurement ramping at 0.2 per unit time (so the derivative term is live):
    # switching from (Kp 1, Kd 0.1) to (Kp 5, Kd 2) would move b by -(5 - 1) 0.5 ... at once; with
    # transfer the output at the switch is the old gains' and only the next change of e feels Kp 5
    ctl = controllers.pid(setpoint=1.0, offset=0.0)
    old, new = controllers.Gains(kp=1.0, ki=10.0, kd=0.1), controllers.Gains(kp=5.0, ki=10.0, kd=2.0)
    dt, m = 1e-3, lambda k: 0.5 + 0.2 * dt * k  # noqa: E731
    state = ctl.init(m(0), jnp.float64)
    for k in range(1, 6):
        state, b = ctl.update(state, old, m(k), dt)
    _, b_old = ctl.update(state, old, m(6), dt)  # what the old gains would output at the switch
    _, b_jump = ctl.update(state, new, m(6), dt)  # switching without transfer
    moved = ctl.transfer(state, old, new, m(6), dt)
    moved, b_new = ctl.update(moved, new, m(6), dt)
    assert float(b_new) == pytest.approx(float(b_old), abs=1e-12)
    assert abs(float(b_jump) - float(b_old)) > 1.0  # the bump transfer removes: (Kp2 - Kp) e + ...
    # afterwards the new gains act on the increments: b' = Ki e - Kp m' (Kd m'' = 0 on a ramp)
    _, b_next = ctl.update(moved, new, m(7), dt)
    e7 = 1.0 - m(7)
    assert float(b_next - b_new) == pytest.approx(new.ki * e7 * dt - new.kp * 0.2 * dt, rel=1e-6)
