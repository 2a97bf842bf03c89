"""Nonlinear dynamics: dissipation relation, bistability, classifier and Lyapunov exponents on
cases whose answers are known (analytic, or from the independent event-driven solver)."""

import math

import numpy as np
import pytest
import reference as ref

import afmjax as aj
from afmjax import dynamics as dyn


def test_dissipation_force_integral_matches_phase_formula():
    # smooth penalty contact (r = 0.5), b = 0.8 A_f: a period-1 steady state. The force integral
    # (work of the tip-sample force) and the phase formula (Cleveland 1998) must agree to 2 %.
    # The formula counts the damping of the first harmonic only; the rest of the difference
    # must be the higher harmonics' damping, which the run measures (all harmonics).
    p = aj.replace(aj.get_preset("tapping").params, base=40e-9, restitution=0.5)
    st = dyn.steady_state(p, dt=2e-9, periods=600, window=300, mode="smooth", x64=True)
    r = st.row
    assert st.regime == "period-1"
    e_force, e_phase = r["dissipated_energy_aJ_per_period"], r["phase_dissipation_aJ_per_period"]
    assert e_force > 5.0  # aJ: a real loss, not round-off
    assert e_phase == pytest.approx(e_force, rel=0.02)  # measured 0.9 %
    k, Q = float(p.k[0]), float(p.Q[0])
    a = r["amplitude_nm"] * 1e-9
    first_harmonic_damping = math.pi * k * a * a / Q / 1e-18  # at w = w0
    higher = r["damping_loss_aJ_per_period"] - first_harmonic_damping
    assert higher > 0
    # measured: difference 0.096 aJ, higher harmonics 0.091 aJ, drive-work discretisation 0.005
    assert e_phase - e_force == pytest.approx(higher, abs=0.02)


def _jump(rows):
    """Base height between the last attractive (phase < -90) and first repulsive row, in the
    order of the rows; None without such a pair."""
    for a, b in zip(rows, rows[1:], strict=False):
        if (a["phase_deg"] < -90) != (b["phase_deg"] < -90):
            return 0.5 * (a["base_nm"] + b["base_nm"])
    return None


@pytest.mark.slow  # ~20-40 s on 2 cores: run with -m slow (CI runs both)
def test_approach_retract_stiff_small_amplitude_is_bistable():
    # Garcia & San Paulo 1999: stiff sample, small free amplitude -> a step between the
    # attractive (phase < -90, no contact) and repulsive branches, at different heights on
    # approach and retract. Stiff: E_s = 165 GPa; A_f = 5 nm, R = 50 nm.
    p = aj.apply_overrides(aj.get_preset("tapping").params, ["R=50e-9", "drive_amplitude=5e-9"])
    out = dyn.approach_retract(p, from_nm=5.6, to_nm=4.4, step_nm=0.1, dt=4e-9, periods=200, window=30)
    jump_in = _jump(out["approach"])
    jump_out = _jump(out["retract"])
    assert jump_in is not None and jump_out is not None
    # measured: approach jumps at 4.65 nm, retract at 5.25 nm: hysteresis 0.6 nm
    assert jump_out - jump_in > 0.3
    inside = [
        (a, r) for a, r in zip(out["approach"], out["retract"][::-1], strict=True) if jump_in < a["base_nm"] < jump_out
    ]
    assert inside
    for a, r in inside:  # two coexisting states: attractive without contact, repulsive with it
        assert a["phase_deg"] < -90 < r["phase_deg"]
        a0_nm = p.a0 * 1e9
        assert a["min_distance_nm"] > a0_nm > r["min_distance_nm"]
        assert r["amplitude_nm"] > a["amplitude_nm"]


@pytest.mark.slow  # ~20-40 s on 2 cores: run with -m slow (CI runs both)
def test_approach_retract_soft_large_amplitude_has_no_hysteresis():
    # large free amplitude (50 nm) on a soft sample (1 GPa): a smooth transition, one branch.
    p = aj.apply_overrides(aj.get_preset("tapping").params, ["R=20e-9", "E_sample=1e9"])
    # 300 periods a step: the grazing point b = A_f relaxes slowly (the contact fades as the
    # amplitude grows), 200 periods after a 1 nm step left it 1 deg short
    out = dyn.approach_retract(p, from_nm=51, to_nm=45, step_nm=0.5, dt=4e-9, periods=300, window=50)
    for a, r in zip(out["approach"], out["retract"][::-1], strict=True):
        # measured <= 0.02 deg: the irregular orbit's window scatter (~1e-4)
        assert abs(a["phase_deg"] - r["phase_deg"]) < 0.2
        assert a["amplitude_nm"] == pytest.approx(r["amplitude_nm"], rel=1e-3)
    assert out["approach"][-1]["phase_deg"] > -90  # repulsive at the end, reached smoothly


def test_linear_free_oscillator_is_free_with_the_analytic_exponent():
    # base 1 um above the sample: a linear damped oscillator; largest Lyapunov exponent -w0/(2Q)
    p = aj.replace(aj.get_preset("tapping").params, base=1e-6)
    st = dyn.steady_state(p, dt=8e-9, periods=100, window=20)
    assert st.regime == "free"
    lam = dyn.lyapunov(p, dt=8e-9, periods=100, transient=10, mode="exact", x64=True)
    w0, Q = 2 * math.pi * float(p.f[0]), float(p.Q[0])
    # the scheme's damping is exact to O((w dt)^2) = 2e-4
    assert lam["exponent_per_s"] == pytest.approx(-w0 / (2 * Q), rel=1e-3)


def _reference_strobe(p, periods, last):
    c = ref.constants_from(p, 0.0)
    T = 1e6 / float(p.drive_frequency[0])  # us
    # from the free linear oscillation, like afmjax's start="free"
    w, wd, g = c["w"], c["wd"], c["g"]
    h = c["F_d"] / c["m"] / complex(w * w - wd * wd, wd * g)
    z0, v0 = (h * complex(0, -1)).real, (h * wd).real  # z = Im(h e^{i wd t})
    _, _, pieces = ref.solve(c, periods * T, z0=z0, v0=v0)
    return ref.sample(pieces, np.arange(periods - last, periods) * T)


@pytest.mark.parametrize("base_nm, period", [(40.0, 1), (45.0, 2)])
def test_impact_oscillator_period_windows_match_reference(base_nm, period):
    # thesis-single (100 kHz drive, 0.35 of resonance), r = 0.5: b = 40 nm is a period-1 orbit
    # with two impacts per period, b = 45 nm a period-2 orbit with three impacts per two periods,
    # both found independently by the event-driven SciPy solver (tests/reference.py)
    p = aj.replace(aj.get_preset("thesis-single").params, base=base_nm * 1e-9, restitution=0.5)
    st = dyn.steady_state(p, dt=2e-9, periods=200, window=16, mode="exact", x64=True)
    assert (st.regime, st.period) == ("period-1" if period == 1 else "period-n", period)
    zr = _reference_strobe(p, 200, 4)
    assert np.max(np.abs(zr[period:] - zr[:-period])) < 1e-6  # the reference repeats too
    if period == 2:
        assert abs(zr[1] - zr[0]) > 1.0  # and does not with period 1
    # the same orbit: measured 1.1e-4 nm at 2 and 4 ns, far below the period-2 split (6 nm)
    ours = st.strobe[-4:]
    shift = np.argmin([np.max(np.abs(np.roll(ours, s) - zr)) for s in range(period)])
    assert np.max(np.abs(np.roll(ours, shift) - zr)) < 1e-3


def test_chaotic_case_has_a_positive_exponent_stable_under_halving_dt():
    # thesis-single, smooth contact of 100 ns, b = 45 nm: no period up to 8 in the strobe, and a
    # positive largest exponent that does not move when dt halves (measured 0.51, 0.49 per
    # period at 8 and 4 ns over 400 periods; the bound is the estimate's scatter over 400 periods)
    p = aj.replace(aj.get_preset("thesis-single").params, base=45e-9, contact_time=100e-9)
    lams = [dyn.lyapunov(p, dt=dt, periods=400, transient=300)["exponent_per_period"] for dt in (8e-9, 4e-9)]
    assert min(lams) > 0.2
    assert lams[1] == pytest.approx(lams[0], rel=0.2)
    st = dyn.steady_state(p, dt=4e-9, periods=400, window=64, mode="smooth")
    amp = st.row["amplitude_nm"]
    assert dyn.classify(st.strobe, amplitude_nm=amp, contact=True) == ("aperiodic", 0)
    assert dyn.classify(st.strobe, amplitude_nm=amp, contact=True, lyapunov_per_s=lams[1]) == ("chaotic", 0)


def test_classifier_on_synthetic_sequences():
    rng = np.random.default_rng(0)
    p3 = np.tile([1.0, -2.0, 0.5], 20) + 1e-6 * rng.standard_normal(60)
    assert dyn.classify(p3, amplitude_nm=10.0, contact=True) == ("period-n", 3)
    assert dyn.classify(np.full(30, 2.0), amplitude_nm=10.0, contact=True) == ("period-1", 1)
    assert dyn.classify(rng.standard_normal(60), amplitude_nm=10.0, contact=True)[0] == "aperiodic"
    assert dyn.classify(np.full(30, np.nan), amplitude_nm=10.0, contact=True)[0] == "diverged"
    assert dyn.classify(np.full(30, 2.0), amplitude_nm=10.0, contact=True, probe_loss_fraction=0.9)[0] == ("probe-loss")
    # a loop whose tip never reaches the sample has lost it, whatever its estimator's flag says
    assert dyn.classify(np.full(30, 2.0), amplitude_nm=10.0, contact=False, loop=True)[0] == "probe-loss"
    assert dyn.classify(np.full(30, 2.0), amplitude_nm=10.0, contact=False)[0] == "free"
