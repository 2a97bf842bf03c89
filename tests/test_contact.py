"""Contact laws: smooth penalty calibration, finite gradients, resting contact, step edges."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import afmjax as aj
from afmjax.contact import SMOOTH_EPS, penalty_coefficients, penalty_force


@pytest.mark.parametrize("r, tol", [(0.9, 2e-3), (0.6, 2e-2)])
def test_smooth_contact_has_the_calibrated_restitution(r, tol):
    # one bounce of a bare impact oscillator (no interaction force, no damping) at the known
    # speed s = w sqrt(A^2 - d^2): the energy the penalty takes gives its effective restitution.
    # Convergence study (contact 20 ns; dt = 1, 0.5, 0.25 ns): r = 0.9 -> 0.89991, 0.89955,
    # 0.90162; r = 0.6 -> 0.5883, 0.5977, 0.6037. The explicit penalty damping (zeta = 0.16 at
    # r = 0.6) costs ~2 % at 20 steps per contact; the cantilever's own spring and the smoothing
    # leave ~0.5 % at fine steps. Tolerances: that study, rounded up.
    p = aj.get_preset("tapping").params
    q = dataclasses.replace(
        p, H=0.0, force_model="vdw", Q=np.array([1e12]), restitution=r, drive_phase=np.array([np.pi / 2]), base=25e-9
    )
    run = aj.make_run(q, dt=1e-9, periods=1.0, window=1.0, start="free", mode="smooth", x64=True)
    s = aj.summary(aj.simulate(q, aj.flat(0.0), run), q, run)  # one contact, at 0.58 periods
    lost = s["dissipated_energy_aJ_per_period"] * s["window_periods"]
    w = 2 * np.pi * float(q.f[0])
    kinetic = 0.5 * float(aj.modal_mass(q)[0]) * (w * np.sqrt(50e-9**2 - 25e-9**2)) ** 2 / 1e-18
    assert np.sqrt(1 - lost / kinetic) == pytest.approx(r, abs=tol)


def test_penalty_calibration_formula():
    # Kelvin-Voigt contact: r = exp(-zeta pi / sqrt(1 - zeta^2)), half damped period = contact time
    k_c, c_c = penalty_coefficients(0.9, 0.02, 13.0)
    zeta = c_c / (2 * np.sqrt(k_c * 13.0))
    assert np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2)) == pytest.approx(0.9, rel=1e-9)
    assert np.pi / (np.sqrt(k_c / 13.0) * np.sqrt(1 - zeta**2)) == pytest.approx(0.02, rel=1e-9)


def test_penalty_and_force_gradients_finite_everywhere():
    k_c, c_c = penalty_coefficients(0.9, 0.02, 13.0)
    d_pen = jax.grad(lambda l: penalty_force(l, -1.0, k_c, c_c))
    d_dmt = jax.grad(lambda l: aj.interaction_force(l, hr6=0.05, a0=0.42, hertz=250.0, model="dmt"))
    for l in [-2.0, -SMOOTH_EPS, 0.0, SMOOTH_EPS, 0.42, 0.4200001, 5.0, 1e4]:
        assert jnp.isfinite(d_pen(jnp.float32(l)))
        assert jnp.isfinite(d_dmt(jnp.float32(l)))


def test_tip_pressed_into_the_sample_rests_on_it():
    # base 5 nm below the surface, no drive: the spring holds the tip on the sample (l = 0); the
    # resting rule must neither bounce nor let the tip sink, and counts no impacts
    p = dataclasses.replace(aj.get_preset("tapping").params, drive_amplitude=np.array([0.0]), base=-5e-9, H=0.0)
    run = aj.make_run(p, dt=1e-9, periods=5, window=5, start="rest")
    s = aj.summary(aj.simulate(p, aj.flat(0.0), run), p, run)
    assert s["min_distance_nm"] > -1e-4
    assert s["mean_deflection_nm"] == pytest.approx(5.0, abs=1e-3)
    assert s["impacts_per_period"] == 0


def test_sharp_step_edge_carries_the_tip():
    # a 30 nm sharp step under a tip at 0.5 m/s lateral speed: the surface rises instantly, the
    # tip is carried onto it and never left inside
    p = aj.get_preset("thesis-single").params
    surf = aj.step(6e-9, 36e-9, 25e-9, 0.0, scan_speed=1.0)
    run = aj.make_run(p, dt=1e-9, periods=10, window=10)
    res = aj.simulate(p, surf, run)
    s = aj.summary(res, p, run)
    assert np.isfinite(s["amplitude_nm"])
    assert s["min_distance_nm"] > -1e-3
    z, sigma = np.asarray(res.trace.deflection), np.asarray(res.trace.sample)
    assert sigma[-1] == pytest.approx(36.0)
    assert np.all(p.base * 1e9 + z - sigma > -1e-3)


def test_force_laws_match_their_formulas():
    # Table 4.1 values in internal units (nm, nN): H R / 6 and (4/3) E* sqrt(R) written out here
    H, R, a0 = 1.4e-19 / 1e-18, 2.0, 0.42
    E_star = 1.0 / (2 * (1 - 0.27**2) / 165.0)  # GPa, tip and sample alike
    assert float(aj.effective_modulus(165.0, 0.27, 165.0, 0.27)) == pytest.approx(E_star, rel=1e-12)
    kw = dict(hr6=H * R / 6, a0=a0, hertz=4.0 / 3.0 * E_star * np.sqrt(R))
    for l in (5.0, 1.0, 0.5):
        assert float(aj.interaction_force(l, model="dmt", **kw)) == pytest.approx(-H * R / (6 * l**2), rel=1e-12)
        assert float(aj.interaction_force(l, model="hertz", **kw)) == 0.0
    for l in (0.42, 0.2, -0.3):
        rep = 4.0 / 3.0 * E_star * np.sqrt(R) * (a0 - l) ** 1.5
        adh = -H * R / (6 * a0**2)
        assert float(aj.interaction_force(l, model="dmt", **kw)) == pytest.approx(adh + rep, rel=1e-12)
        assert float(aj.interaction_force(l, model="hertz", **kw)) == pytest.approx(rep, rel=1e-12, abs=1e-15)
        assert float(aj.interaction_force(l, model="vdw", **kw)) == pytest.approx(adh, rel=1e-12)
    # continuous at a0 (eq. 3.4): both branches give -H R / (6 a0^2) there
    below = float(aj.interaction_force(a0 - 1e-9, model="dmt", **kw))
    above = float(aj.interaction_force(a0 + 1e-9, model="dmt", **kw))
    assert below == pytest.approx(above, rel=1e-6)
