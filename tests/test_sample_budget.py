"""What the sample feels (dissipation, impacts, impulse per tap), the sample budget, and Q-control
as built (its delay, its drive limit, the detector's noise in its loop)."""

import dataclasses

import jax
import numpy as np
import pytest

import afmjax as aj
import tuning
from tuning.compare import Judged, _entry
from tuning.methods import MethodResult
from tuning.objective import BUDGET_PENALTY, METRICS, combine, configure

FAR = 1e-6


def test_an_impacts_dissipation_is_the_reset_laws_loss():
    # without the van der Waals force (H = 0) and with a0 -> 0 (no repulsive zone before the
    # impact plane, whose discrete-time work is not zero: measured 3 % of the loss at a0 0.165 nm)
    # the only tip-sample work is the impacts', each losing (1 - r^2) m_eff s^2 / 2 at approach
    # speed s (the reset law); the window's dissipation is the sum over the buffer's impacts.
    # Tolerance: float32 sums over ~1e4 steps, 1e-4 (measured 1e-6)
    p = aj.get_preset("tapping").params
    p = aj.replace(p, H=0.0, a0=1e-13, base=45e-9)  # A_f 50 nm over a base at 45 nm: taps
    run = aj.make_run(p, dt=8e-9, periods=60, window=40, start="free", impact="reset")
    res = aj.simulate(p, aj.flat(0.0), run)
    w = res.window(p.n_modes, p.n_tones)
    impacts = int(np.asarray(w.impacts))
    assert impacts >= 5  # measured: 10 in the 40 periods (the amplitude settles to graze the sample)
    starts = run.window_start
    rows = np.asarray(res.impacts)[: int(np.asarray(res.counters)[1])]
    speeds = rows[rows[:, 0] >= starts, 2]  # [nm/us]
    assert len(speeds) == impacts
    m_eff = float(res.model.m_eff)  # [1e-12 kg]
    r = float(p.restitution)
    expected = np.sum(0.5 * (1 - r**2) * m_eff * speeds.astype(float) ** 2)  # [aJ]
    assert float(w.dissipated) == pytest.approx(expected, rel=1e-4)
    assert float(w.sample_loss) == pytest.approx(expected, rel=1e-4)  # the sample's frame: the same, base fixed
    assert float(w.sum_speed) == pytest.approx(np.sum(speeds), rel=1e-5)


def _judged(dissipation, force=(1.0, 1.0)):
    """A fake judgement of 2 surfaces x 3 replicas with the given per-surface dissipation and peak force."""
    runs = np.ones((2, 3, len(METRICS)))
    runs[:, :, METRICS.index("dissipation_aJ_per_period")] = np.asarray(dissipation)[:, None]
    runs[:, :, METRICS.index("peak_force_nN")] = np.asarray(force)[:, None]
    return Judged(runs.mean(axis=1), runs.std(axis=1), None, runs)


def test_a_pick_over_the_budget_is_marked_and_penalised():
    r = MethodResult({"kp": 1.0}, 1, 1, {}, {})
    under = _entry("m", r, {"kp": 1.0}, _judged([5.0, 8.0]), ("a", "b"), "mean", 10.0)
    over = _entry("m", r, {"kp": 1.0}, _judged([5.0, 12.0]), ("a", "b"), "mean", 10.0)
    assert under["within_budget"] and under["over_budget"] == []
    assert not over["within_budget"] and over["over_budget"] == ["b"]
    assert over["surfaces"]["b"]["dissipation_aJ_per_period"] == 12.0
    assert over["surfaces"]["b"]["dissipation_aJ_per_period_p95"] == 12.0
    # the tuners' objective: unchanged within the budget, the excess penalised beyond it
    m_under, m_over = _judged([5.0, 8.0]).metrics, _judged([5.0, 12.0]).metrics
    assert float(combine(m_under, budget=10.0)) == float(combine(m_under))
    assert float(combine(m_over, budget=10.0)) == pytest.approx(np.mean([1.0, 1.0 * (1 + BUDGET_PENALTY * 0.2)]))


def test_a_force_bound_marks_and_penalises_a_pick_like_the_dissipation():
    from tuning.objective import Budget

    r = MethodResult({"kp": 1.0}, 1, 1, {}, {})
    budget = Budget(dissipation_aj=10.0, force_nn=4.0)
    # within the dissipation on both surfaces, 50 % over the force bound on the first
    judged = _judged([5.0, 8.0], force=[6.0, 2.0])
    entry = _entry("m", r, {"kp": 1.0}, judged, ("a", "b"), "mean", budget)
    assert not entry["within_budget"] and entry["over_budget"] == ["a"]
    assert entry["surfaces"]["a"]["peak_force_nN"] == 6.0
    ise = judged.metrics[:, 0]
    expected = np.mean([ise[0] * (1 + BUDGET_PENALTY * 0.5), ise[1]])
    assert float(combine(judged.metrics, budget=budget)) == pytest.approx(expected)
    # a number is the dissipation bound alone: the force is then free
    assert float(combine(judged.metrics, budget=10.0)) == pytest.approx(float(np.mean(ise)))


def test_a_force_bound_needs_the_contact_resolved():
    # with the impact law the contact is an impulse: the peak force leaves it out, so no bound on it
    with pytest.raises(aj.ParameterError, match="max_force_nn"):
        tuning.compare(tuning.make_problem(), max_force_nn=5.0)
    with pytest.raises(aj.ParameterError, match="max_force_nn"):
        tuning.compare(tuning.make_problem(impact="none"), max_force_nn=-1.0)


def test_the_drive_limit_sets_the_lowest_effective_q():
    p = aj.get_preset("tapping").params
    Q = float(p.Q[0])
    # at resonance the drive rises by Q / Q_eff: a limit of 10 stops at Q / 10
    assert aj.q_floor(p, 10.0) == pytest.approx(Q / 10.0, rel=1e-6)
    assert float(aj.drive_scale(p, Q / 10.0)) == pytest.approx(10.0, rel=1e-6)
    with pytest.raises(aj.ParameterError, match="drive_limit"):
        aj.q_controlled(p, 5.0)
    assert aj.q_controlled(p, 5.0, drive_limit=None).q_gain == pytest.approx(1 / 5 - 1 / Q, rel=1e-6)
    with pytest.raises(aj.ParameterError, match="q_effective"):
        tuning.make_problem(q_effective=5.0)
    # a tuner's request below the floor gets the floor (the drive saturates)
    prep = tuning.prepare(tuning.make_problem(periods=4.0, warm_periods=20.0, surfaces=("flat",)))
    params, _ = configure(prep, ("q_effective",), [3.0])
    assert float(params.q_gain) == pytest.approx(1 / (Q / 10.0) - 1 / Q, rel=1e-5)


def test_q_control_with_its_delay_keeps_the_free_amplitude():
    # a delayed velocity feedback at the drive: 1/Q_eff = 1/Q + G cos(w tau), and a stiffness
    # G m w^2 sin(w tau) that detunes the resonance; q_controlled raises the drive by the exact
    # ratio, so the free amplitude stays 50 nm while the phase moves off -90 degrees to
    # arg 1 / (G w^2 sin(w tau) + i w^2 / Q_eff). Tolerances as the plain Q-control test's
    # (0.5 % and 1 degree: 12 ring-up time constants and the window's lock-in)
    p0 = aj.get_preset("tapping").params
    f = float(p0.drive_frequency[0])
    p0 = aj.replace(p0, base=FAR, q_delay=0.1 / f)
    p = aj.q_controlled(p0, 25.0)
    w = 2 * np.pi * f
    phase = 2 * np.pi * 0.1
    G = (1 / 25.0 - 1 / float(p0.Q[0])) / np.cos(phase)
    assert p.q_gain == pytest.approx(G, rel=1e-6)
    expected = np.degrees(np.angle(1.0 / (G * w * w * np.sin(phase) + 1j * w * w / 25.0)))
    assert abs(expected + 90.0) > 5.0  # the delay's detuning is visible
    run = aj.make_run(p, dt=8e-9, periods=120, window=20, start="rest")
    s = aj.summary(aj.simulate(p, aj.flat(0.0), run), p, run)
    assert s["tones"][0]["amplitude_nm"] == pytest.approx(50.0, rel=5e-3)
    assert s["tones"][0]["phase_deg"] == pytest.approx(expected, abs=1.0)
    with pytest.raises(aj.ParameterError, match="q_delay"):
        aj.q_controlled(aj.replace(p0, q_delay=0.3 / f), 25.0)


def test_detector_noise_drives_the_cantilever_through_q_control():
    # no drive, no thermal force: only the detector's noise, fed back by Q-control with gain G,
    # moves the lever. The force's one-sided density is (G m w w_d D)^2 (deflection and
    # phase-shifted parts together), so <z^2> = S_F / (4 c k) with c = m w / Q_eff (as thermal
    # noise's S_F = 4 k_B T c gives k_B T / k). 8 trajectories of 1500 periods, ~400 correlation
    # times 2 Q_eff / w each: a statistical error ~3 %; 12 % is 4 sigma
    p0 = aj.get_preset("tapping").params
    density = 2e-12  # [m/sqrt(Hz)] large, to stand well above float32 rounding
    p = aj.replace(aj.q_controlled(p0, 10.0), drive_amplitude=np.zeros(1), base=FAR, detector_noise=density)
    run = aj.make_run(p, dt=8e-9, periods=1500, window=1400, start="rest")
    assert "detector" in run.noise  # Q-control reads the deflection: its noise is compiled in
    keys = jax.random.split(jax.random.key(3), 8)
    res = jax.vmap(lambda k: aj.simulate(p, aj.flat(0.0), run, key=k))(keys)
    w = res.window(p.n_modes, p.n_tones)
    var = float(np.mean(np.asarray(w.mode_sq)[:, 0] / np.asarray(w.count))) * 1e-18  # [m^2]
    k, omega = float(p0.k[0]), 2 * np.pi * float(p0.f[0])
    m = k / omega**2
    S_F = (p.q_gain * m * omega * omega * density) ** 2
    expected = S_F * 10.0 / (4 * m * omega * k)
    assert var == pytest.approx(expected, rel=0.12)
    # and without Q-control the detector's noise does not move the lever at all
    quiet = dataclasses.replace(p, q_gain=0.0)
    run0 = aj.make_run(quiet, dt=8e-9, periods=20, window=10, start="rest", noise=("detector",))
    w0 = aj.simulate(quiet, aj.flat(0.0), run0, key=keys[0]).window(1, 1)
    # (what is left is the static van der Waals deflection 1 um above the sample, ~1e-9 nm)
    assert float(w0.mode_sq[0] / w0.count) * 1e-18 < 1e-12 * expected


def test_a_q_controlled_pick_is_judged_against_the_better_zn():
    from tuning.compare import better_zn

    rng = np.random.default_rng(0)
    pick = 1.0 + 0.1 * rng.random((3, 8))
    plain, same = 2.0 * pick, 20.0 * pick  # ZN re-tuned at low Q fails: 10x worse than plain
    r = better_zn(pick, plain, same)
    assert r["zn_reference"] == "plain"
    assert r["ratio_to_zn"] == pytest.approx(0.5) and r["ratio_to_zn_plain"] == pytest.approx(0.5)
    assert r["ratio_to_zn_same_q"] == pytest.approx(0.05)  # the same-instrument ratio alone would flatter 10x
    lo, hi = r["ratio_to_zn_ci95"]
    assert lo <= 0.5 <= hi
    r = better_zn(pick, same, plain)  # and the other way round: the same-Q ZN is the better one
    assert r["zn_reference"] == "same_q" and r["ratio_to_zn"] == pytest.approx(0.5)
    r = better_zn(pick, plain, None)  # ZN found no ultimate gain at that Q_eff: the plain one alone
    assert r["zn_reference"] == "plain" and r["ratio_to_zn"] == pytest.approx(0.5)
    assert r["ratio_to_zn_same_q"] is None and r["ratio_to_zn_same_q_ci95"] is None


def test_the_held_out_problem_changes_speed_and_square_not_the_line():
    p = tuning.make_problem()
    from tuning.problem import held_out_problem, line_of

    h = held_out_problem(p)
    assert h.scan_speed == 2 * p.scan_speed and h.periods == p.periods / 2
    assert line_of(h) == pytest.approx(line_of(p))
    pitch = 0.7 * line_of(p) / 2 / 1e-6
    assert h.surfaces == ("flat", "ramp", f"square:8,{pitch:.6g}")
    tuning.make_problem(**{f: getattr(h, f) for f in ("surfaces", "scan_speed", "periods", "line_length")})
