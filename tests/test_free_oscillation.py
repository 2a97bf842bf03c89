"""Far from the sample the cantilever is a linear oscillator: amplitude and phase are analytic."""

import jax
import numpy as np
import pytest
from helpers import linear_response, run_summary

import afmjax as aj

FAR = 1e-6  # base 1 um above the sample: interaction force ~1e-8 nN, response ~1e-9 nm


def _drive_force(p, k):
    """Tone k's force from its stated free amplitude on mode k (eq. 3.3 / 3.5), written anew."""
    H = linear_response(p.k[k], p.f[k], p.Q[k], p.drive_frequency[k], 1.0)
    return p.drive_amplitude[k] / abs(H)


def test_tapping_from_rest_reaches_linear_resonance():
    # from rest the transient decays as exp(-t w/2Q): 12 time constants (= 12 x 32 periods)
    # leave 6e-6 of it, far below the 0.5 % asked for
    s, *_ = run_summary("tapping", base=FAR, periods=400, start="rest")
    p = aj.get_preset("tapping").params
    expected = abs(linear_response(p.k[0], p.f[0], p.Q[0], p.drive_frequency[0], _drive_force(p, 0)))
    assert expected == pytest.approx(50e-9, rel=1e-9)  # at resonance the stated A_f
    tone = s["tones"][0]
    assert tone["amplitude_nm"] * 1e-9 == pytest.approx(expected, rel=5e-3)
    assert tone["phase_deg"] == pytest.approx(-90.0, abs=1.0)
    assert s["amplitude_nm"] * 1e-9 == pytest.approx(expected, rel=5e-3)


def test_off_resonance_thesis_single_amplitude_and_phase():
    # 100 kHz drive on a 285 kHz cantilever: the response is in phase (phi ~ -1.3 deg), |H| analytic
    s, *_ = run_summary("thesis-single", base=FAR, periods=40, start="free")
    p = aj.get_preset("thesis-single").params
    H = linear_response(p.k[0], p.f[0], p.Q[0], p.drive_frequency[0], _drive_force(p, 0))
    assert s["tones"][0]["amplitude_nm"] * 1e-9 == pytest.approx(abs(H), rel=5e-3)
    assert s["tones"][0]["phase_deg"] == pytest.approx(np.degrees(np.angle(H)), abs=1.0)


def test_bimodal_modes_each_answer_their_own_tone():
    s, *_ = run_summary("thesis-bimodal", base=FAR, periods=12, window=10, start="free")
    p = aj.get_preset("thesis-bimodal").params
    for i in range(2):
        H = linear_response(p.k[i], p.f[i], p.Q[i], p.drive_frequency[i], _drive_force(p, i))
        assert abs(H) == pytest.approx(p.drive_amplitude[i], rel=1e-9)
        assert s["modes"][i]["amplitude_nm"] * 1e-9 == pytest.approx(abs(H), rel=5e-3)
        assert s["modes"][i]["phase_deg"] == pytest.approx(-90.0, abs=1.0)
    # the tip deflection at each tone is the sum of both modes' linear responses
    for k in range(2):
        F = _drive_force(p, k)
        total = sum(linear_response(p.k[i], p.f[i], p.Q[i], p.drive_frequency[k], F) for i in range(2))
        assert s["tones"][k]["amplitude_nm"] * 1e-9 == pytest.approx(abs(total), rel=5e-3)
        assert s["tones"][k]["phase_deg"] == pytest.approx(np.degrees(np.angle(total)), abs=1.0)


@pytest.mark.parametrize("gain", [0.01, -0.005])
def test_q_control_sets_the_effective_quality_factor(gain):
    # velocity feedback -G m w z' adds G to 1/Q: at resonance the drive (calibrated for Q) then
    # gives A_f Q_eff / Q = A_f / (1 + G Q); G = -0.005 doubles Q, G = 0.01 halves it
    p = aj.replace(aj.get_preset("tapping").params, base=FAR, q_gain=gain)
    s, *_ = run_summary("tapping", params=p, periods=600, start="rest")
    Q = float(p.Q[0])
    assert s["tones"][0]["amplitude_nm"] == pytest.approx(50.0 / (1 + gain * Q), rel=5e-3)
    assert s["tones"][0]["phase_deg"] == pytest.approx(-90.0, abs=1.0)
    with pytest.raises(aj.ParameterError, match="q_gain"):
        aj.apply_overrides(p, ["q_gain=-0.02"])


def _ring_up(t, w, q, wd, f):
    """Analytic z(t) of z'' + (w/q) z' + w^2 z = f sin(wd t) from rest (particular + homogeneous)."""
    H = 1.0 / (w**2 - wd**2 + 1j * w * wd / q)
    zp = np.imag(f * H * np.exp(1j * wd * t))
    z0, v0 = np.imag(f * H), np.imag(1j * wd * f * H)  # the homogeneous part cancels these at t = 0
    zeta = 1.0 / (2 * q)
    wn = w * np.sqrt(1 - zeta**2)
    c1, c2 = -z0, (-v0 - zeta * w * z0) / wn
    return zp + np.exp(-zeta * w * t) * (c1 * np.cos(wn * t) + c2 * np.sin(wn * t))


def test_q_controlled_keeps_the_free_amplitude_and_shortens_the_ring_up():
    # Q_eff = 25 with the drive raised 4x: the steady free amplitude stays 50 nm at resonance, and
    # the ring-up from rest is that of a Q = 25 oscillator (time constant 28 us, 8 periods)
    p0 = aj.replace(aj.get_preset("tapping").params, base=FAR)
    p = aj.q_controlled(p0, 25.0)
    assert float(p.q_gain) == pytest.approx(1 / 25 - 1 / float(p0.Q[0]))
    s, *_ = run_summary("tapping", params=p, periods=300, start="rest")  # 11 time constants
    assert s["tones"][0]["amplitude_nm"] == pytest.approx(50.0, rel=5e-3)
    assert s["tones"][0]["phase_deg"] == pytest.approx(-90.0, abs=1.0)
    run = aj.make_run(p, dt=1e-9, periods=16, window=16, start="rest", records=16 * 50, x64=True)
    z = np.asarray(aj.simulate(p, aj.flat(0.0), run).trace.deflection)
    t = np.arange(1, len(z) + 1) * run.record_every * 1e-9  # record ends [s]
    w, wd = 2 * np.pi * float(p0.f[0]), 2 * np.pi * float(p0.drive_frequency[0])
    ref = _ring_up(t, w, 25.0, wd, 50e-9 * w * wd / 25.0) * 1e9  # the force that gives 50 nm at Q_eff
    # the scheme's velocity (mid-step) lags by dt / 2: a phase error up to w dt / 2 = 9e-4 of A
    # (measured: 0.020 nm, 4e-4)
    assert np.max(np.abs(z - ref)) < 2e-3 * 50.0
    # and the Q = 100 ring-up (drive unchanged) is a different curve: the check can tell them apart
    assert np.max(np.abs(ref - _ring_up(t, w, 100.0, wd, 50e-9 * w * wd / 100.0) * 1e9)) > 10.0


def test_q_controlled_params_share_the_plain_params_compiled_program():
    # a concrete Q_eff gives a Python-scalar gain like the preset's 0.0, so that a run at a fixed
    # Q_eff reuses the program compiled for the instrument without Q-control; a traced Q_eff
    # (tuned) stays traced
    p0 = aj.get_preset("tapping").params
    p = aj.q_controlled(p0, 25.0)
    assert isinstance(p.q_gain, float)
    assert p.q_gain == pytest.approx(1 / 25 - 1 / float(p0.Q[0]), rel=1e-6)  # float32's rounding
    f = jax.jit(lambda params: params.q_gain * params.drive_amplitude[0])
    assert f.lower(p).as_text() == f.lower(p0).as_text()  # one program for both
    traced = jax.jit(lambda q: aj.q_controlled(p0, q).q_gain)(25.0)
    assert float(traced) == pytest.approx(p.q_gain, rel=1e-6)


@pytest.mark.parametrize("delay_fraction", [0.25, 0.125])
def test_delayed_q_control_matches_the_linear_response(delay_fraction):
    # delayed velocity feedback at the drive w = w_1: -G m w (z' cos(w tau) + w z sin(w tau)) adds
    # G w cos(w tau) to the damping rate and G w^2 sin(w tau) to the stiffness, so the linear
    # steady amplitude is A_f / hypot(1 + G Q cos(w tau), G Q sin(w tau)); a quarter-period delay
    # is a pure stiffness change (the Q is untouched)
    gain = 0.01
    p0 = aj.get_preset("tapping").params
    tau = delay_fraction / float(p0.drive_frequency[0])
    p = aj.replace(p0, base=FAR, q_gain=gain, q_delay=tau)
    s, *_ = run_summary("tapping", params=p, periods=600, start="rest")
    Q, phase = float(p.Q[0]), 2 * np.pi * delay_fraction
    expected = 50.0 / np.hypot(1 + gain * Q * np.cos(phase), gain * Q * np.sin(phase))
    # 600 periods = 5.4 of the slowest amplitude time constant 2 Q_eff / w: transient < 5e-3
    assert s["tones"][0]["amplitude_nm"] == pytest.approx(expected, rel=5e-3)
