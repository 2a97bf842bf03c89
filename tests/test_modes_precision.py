"""Smooth vs exact contact, float32 vs float64, and gradients through the smooth scan."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest
from helpers import run_summary

import afmjax as aj

B = 45e-9  # 0.9 A_f above a flat sample at 0


@pytest.fixture(scope="module")
def steady():
    """tapping from rest for 200 periods (6 amplitude time constants), both modes and precisions."""
    out = {}
    for mode in ("exact", "smooth"):
        for x64 in (True, False):
            out[mode, x64] = run_summary("tapping", base=B, periods=200, start="rest", mode=mode, x64=x64)
    return out


def test_smooth_and_exact_agree_at_the_set_point(steady):
    for x64 in (True, False):
        e, s = steady["exact", x64][0], steady["smooth", x64][0]
        assert s["amplitude_nm"] == pytest.approx(e["amplitude_nm"], rel=0.02)
        assert s["tones"][0]["amplitude_nm"] == pytest.approx(e["tones"][0]["amplitude_nm"], rel=0.02)
        # the mean deflection (~0.11 nm, set by the attractive force) is the more sensitive one
        assert s["mean_deflection_nm"] == pytest.approx(e["mean_deflection_nm"], rel=0.02)


@pytest.mark.parametrize("mode", ["exact", "smooth"])
def test_float32_matches_float64(mode, steady):
    d, f = steady[mode, True][0], steady[mode, False][0]
    assert f["amplitude_nm"] == pytest.approx(d["amplitude_nm"], rel=1e-3)
    # the mean deflection (0.11 nm) is a small difference of large excursions: on this irregular
    # orbit it scatters by ~0.3 % between runs that differ only in rounding or dt (measured
    # against the SciPy reference at 0.5/1/2 ns: 0.1089..0.1098 vs 0.1095), so 1e-3 of it is
    # below what the dynamics reproduce; it is held to 5e-3 of itself, i.e. 1e-5 of the amplitude
    assert f["mean_deflection_nm"] == pytest.approx(d["mean_deflection_nm"], rel=5e-3)
    assert f["tones"][0]["amplitude_nm"] == pytest.approx(d["tones"][0]["amplitude_nm"], rel=1e-3)
    assert f["tones"][0]["phase_deg"] == pytest.approx(d["tones"][0]["phase_deg"], rel=1e-3)


@pytest.fixture(scope="module")
def grad_setup(steady):
    """Amplitude over 20 periods started from the engaged steady state, as a function of (b, Q)."""
    p = dataclasses.replace(aj.get_preset("tapping").params, base=B)

    def make(x64):
        y0 = steady["smooth", x64][1].state
        run = aj.make_run(p, dt=1e-9, periods=20, window=10, mode="smooth", x64=x64)

        def amplitude(base, Q):
            q = dataclasses.replace(p, base=base, Q=jnp.reshape(Q, (1,)))
            return aj.tone_lockin(aj.simulate(q, aj.flat(0.0), run, initial=y0), q)[0][0]

        return amplitude

    return make


def test_gradients_match_finite_differences(grad_setup):
    b0, Q0 = B, 100.0
    amp64 = grad_setup(True)
    g_b, g_Q = jax.grad(amp64, argnums=(0, 1))(b0, Q0)
    # central differences in float64; steps chosen where the FD estimate is flat (1e-3 nm, 1e-3)
    fd_b = (amp64(b0 + 1e-12, Q0) - amp64(b0 - 1e-12, Q0)) / 2e-12
    fd_Q = (amp64(b0, Q0 + 1e-3) - amp64(b0, Q0 - 1e-3)) / 2e-3
    assert float(g_b) == pytest.approx(float(fd_b), rel=1e-2)
    assert float(g_Q) == pytest.approx(float(fd_Q), rel=1e-2)
    # float32 reverse pass in scaled units: finite and equal to the float64 derivative
    g32_b, g32_Q = jax.grad(grad_setup(False), argnums=(0, 1))(b0, Q0)
    assert jnp.isfinite(g32_b) and jnp.isfinite(g32_Q)
    assert float(g32_b) == pytest.approx(float(fd_b), rel=1e-2)
    assert float(g32_Q) == pytest.approx(float(fd_Q), rel=1e-2)
