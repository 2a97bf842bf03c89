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
