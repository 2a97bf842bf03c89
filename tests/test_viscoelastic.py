"""The Kelvin-Voigt contact: -eta sqrt(R (a0 - l)) dl/dt inside contact, its dissipation in the
energy accounts, and the phase-dissipation relation of tapping mode."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import afmjax as aj
from afmjax.forces import contact_damping
from afmjax.reductions import Acc

ETAS = (0.0, 100.0, 500.0, 2000.0)  # Pa s


@pytest.fixture(scope="module")
def steady():
    # tapping at resonance over a hard flat, the DMT law carrying the contact (impact 'none', as
    # the peers model it), base 40 nm: 400 periods settle ~12 amplitude time constants
    p = aj.replace(aj.get_preset("tapping").params, base=40e-9)
    run = aj.make_run(
        p, dt=1e-9, periods=400, window=20, impact="none", start="free", x64=True, records=40, viscous=True
    )  # compiled in: eta is vmapped from 0

    def one(eta):
        r = aj.simulate(aj.replace(p, eta=eta), aj.flat(0.0), run)
        amp, ph = aj.tone_lockin(r, p)
        return r.acc, amp[0], ph[0]

    acc, amp, ph = jax.jit(jax.vmap(one))(jnp.asarray(ETAS))
    A = Acc(1, 1)
    periods = 20.0
    get = lambda name: np.asarray(acc[:, A.index(name)]) / periods  # noqa: E731  aJ per period
    return p, get, np.asarray(amp) * 1e-9, np.asarray(ph)


def test_contact_damping_law():
    a0, visc = 0.42, 3.0
    l = jnp.array([1.0, a0, a0 - 0.01, 0.0, -0.3])
    c = np.asarray(contact_damping(l, a0=a0, visc=visc, model="dmt"))
    np.testing.assert_allclose(c, [0.0, 0.0, visc * 0.1, visc * math.sqrt(a0), visc * math.sqrt(a0 + 0.3)], rtol=1e-12)
    assert np.all(np.asarray(contact_damping(l, a0=a0, visc=visc, model="vdw")) == 0)
    # finite gradient at the contact's edge (the square root's branch is guarded)
    g = jax.grad(lambda x: contact_damping(x, a0=a0, visc=visc))(jnp.asarray(a0))
    assert np.isfinite(float(g))
    p = aj.get_preset("tapping").params
    with pytest.raises(aj.ParameterError, match="eta"):
        aj.validate_params(aj.replace(p, eta=-1.0))
    # a run made for an elastic contact refuses a viscous one; made from viscous params it compiles it
    elastic = aj.make_run(p, dt=1e-9, periods=1, window=1)
    assert not elastic.viscous and aj.make_run(aj.replace(p, eta=10.0), dt=1e-9, periods=1, window=1).viscous
    with pytest.raises(aj.ParameterError, match="viscous"):
        aj.simulate(aj.replace(p, eta=10.0), aj.flat(0.0), elastic)


def test_dissipation_equals_the_viscous_integral(steady):
    _, get, _, _ = steady
    visc, dissipated = get("viscous"), get("dissipated")
    assert visc[0] == 0 and np.all(np.diff(visc) > 0)
    # the work the sample does on the cantilever over whole periods is the viscous integral: the
    # elastic and adhesive forces give back what they take (measured 7e-6 aJ per period at eta 0,
    # against 1.7-33 aJ dissipated)
    np.testing.assert_allclose(dissipated[1:], visc[1:], rtol=1e-3)
    assert abs(dissipated[0]) < 1e-3 * visc[1]


def test_energy_balance_closes_with_the_viscous_loss(steady):
    _, get, _, _ = steady
    balance = get("drive_work") - get("damping_loss") - (get("energy_end") - get("energy_start"))
    # drive in minus damping out minus storage is what the contact took. At eta 0 the scheme's own
    # accounting leaves a residual (first order in dt: -0.022 aJ/period at 1 ns, -0.011 at 0.5 ns,
    # against 2700 aJ of damping loss); the viscous contact must add exactly its integral to it
    residual = balance - get("viscous")
    assert abs(residual[0]) < 3e-5 * get("damping_loss")[0]  # measured 1.0e-5 of it at 1 ns
    np.testing.assert_allclose(residual[1:], residual[0], atol=1e-3 * get("viscous")[1:].min())


def test_dissipation_grows_as_the_phase_formula_says(steady):
    p, get, amp, ph = steady
    # E_dis = -pi F0 A sin(phi) - pi m w0 w A^2 / Q (Cleveland et al. 1998, from the drive's work
    # and the first harmonic's damping loss). It neglects the higher harmonics' damping: the
    # reading at eta 0, where nothing dissipates, is that error; its change with eta must follow
    # the viscous integral within it
    k, Q, A0 = float(p.k[0]), float(p.Q[0]), float(p.drive_amplitude[0])
    w0, w = 2 * math.pi * float(p.f[0]), 2 * math.pi * float(p.drive_frequency[0])
    m = k / w0**2
    F0 = m * A0 * abs(complex(w0**2 - w**2, w0 * w / Q))
    e_phase = (-math.pi * F0 * amp * np.sin(ph) - math.pi * m * w0 * w * amp**2 / Q) / 1e-18
    baseline = abs(e_phase[0])
    assert baseline < 0.1 * get("viscous")[1]
    np.testing.assert_allclose(e_phase[1:] - e_phase[0], get("viscous")[1:], atol=baseline)
    assert np.all(np.diff(ph) < 0)  # and -sin(phi) grows: the phase falls, -54.1 to -55.3 deg here
