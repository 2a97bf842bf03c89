"""Energy: the impact law's loss, conservation with r = 1, and the drive's work at steady state."""

import dataclasses

import numpy as np
import pytest

import afmjax as aj


def _impact_oscillator(r, dt, *, periods=6):
    """A bare impact oscillator: no interaction force (vdW with H = 0), no damping to speak of
    (Q = 1e12), started by the cosine-drive free state z = A sin(w t), wall at z = -A/2."""
    p = aj.get_preset("tapping").params
    q = dataclasses.replace(
        p, H=0.0, force_model="vdw", Q=np.array([1e12]), restitution=r, drive_phase=np.array([np.pi / 2]), base=25e-9
    )
    run = aj.make_run(q, dt=dt, periods=periods, window=periods, start="free", x64=True)
    res = aj.simulate(q, aj.flat(0.0), run)
    return q, run, res


def _analytic_impacts(A, d, w, r, n):
    t, s, amp, times, speeds = 0.0, None, A, [], []
    t = (np.pi + np.arcsin(d / A)) / w
    s = w * np.sqrt(A**2 - d**2)
    for _ in range(n):
        times.append(t)
        speeds.append(s)
        s = r * s
        amp = np.sqrt(d**2 + (s / w) ** 2)
        t += (np.pi + 2 * np.arcsin(d / amp)) / w
    return np.array(times), np.array(speeds)


@pytest.mark.parametrize("r", [0.9, 0.5])
def test_impact_law_against_analytic_impact_oscillator(r):
    q, run, res = _impact_oscillator(r, 1e-9)
    t, s = aj.impact_list(res, run)
    w = 2 * np.pi * float(q.f[0])
    ta, sa = _analytic_impacts(50e-9, 25e-9, w, r, len(t))
    assert len(t) >= 5
    # second order between impacts: at 1 ns the impact times agree to ~1e-12 s and the speeds
    # to ~1e-6 relative (measured); bounds 10x that
    np.testing.assert_allclose(t, ta, rtol=0, atol=2e-11)
    np.testing.assert_allclose(s, sa, rtol=2e-5)
    # energy lost at each impact is 1/2 m v^2 (1 - r^2): the run's own accounting of the work
    # done by the sample must add up to that over all impacts
    m = float(aj.modal_mass(q)[0])
    lost = np.sum(0.5 * m * s**2 * (1 - r**2)) / 1e-18  # aJ
    summary = aj.summary(res, q, run)
    assert summary["dissipated_energy_aJ_per_period"] * summary["window_periods"] == pytest.approx(lost, rel=1e-4)


def test_conservative_contact_dissipates_nothing():
    # r = 1 and the conservative DMT force: what is left is integration error, which must fall
    # with dt; measured 0.54 aJ/period at 1 ns and 0.21 at 0.5 ns against impact energies of ~1e4 aJ
    p = dataclasses.replace(aj.get_preset("thesis-single").params, restitution=1.0)
    out = []
    for dt in (1e-9, 0.5e-9):
        run = aj.make_run(p, dt=dt, periods=10, window=5, x64=True)
        s = aj.summary(aj.simulate(p, aj.flat(6e-9), run), p, run)
        assert s["impacts_per_period"] >= 1
        out.append(abs(s["dissipated_energy_aJ_per_period"]))
    m = float(aj.modal_mass(p)[0])
    impact_energy = 0.5 * m * (0.04) ** 2 / 1e-18  # ~0.04 m/s impacts
    assert out[0] < 1e-4 * impact_energy
    assert out[1] < 0.7 * out[0]


def test_drive_work_balances_losses_at_steady_state():
    # tapping at b = 0.9 A_f from rest, 300 periods: the drive's work per period equals viscous
    # damping + the tip-sample loss + the change of stored energy (the window is 20 periods)
    p = dataclasses.replace(aj.get_preset("tapping").params, base=45e-9)
    run = aj.make_run(p, dt=1e-9, periods=300, window=20, start="rest", x64=True)
    s = aj.summary(aj.simulate(p, aj.flat(0.0), run), p, run)
    assert s["impacts_per_period"] > 0 and s["dissipated_energy_aJ_per_period"] > 0
    losses = s["damping_loss_aJ_per_period"] + s["dissipated_energy_aJ_per_period"]
    residual = s["drive_work_aJ_per_period"] - losses - s["energy_change_aJ"] / s["window_periods"]
    assert abs(residual) < 1e-3 * s["drive_work_aJ_per_period"]


def test_per_mode_energy_balance_and_intermodal_transfer_of_eq_2_5():
    # thesis-bimodal over a flat at b = 8 nm, forces only (conservative DMT, no impact law).
    # Each mode's own balance: drive work - damping - eq. 2.5 transfer = its stored-energy change.
    # The scheme's per-step energy error leaves a residual, measured 3.6e-6 aJ/period (mode 1)
    # and 1.6e-6 (mode 2) at 4 ns, 1.7e-6 and 4.5e-7 at 2 ns: it converges with dt; bound 1e-5.
    p = aj.replace(aj.get_preset("thesis-bimodal").params, base=8e-9)
    kw = dict(dt=4e-9, impact="none", x64=True, records=1)
    settled = aj.simulate(p, aj.flat(0.0), aj.make_run(p, periods=300, window=1, start="free", **kw))
    run = aj.make_run(p, periods=100, window=100, **kw)
    s = aj.summary(aj.simulate(p, aj.flat(0.0), run, initial=settled.state), p, run)
    keys = (
        "mode_energy_transfer_aJ_per_period",
        "mode_drive_work_aJ_per_period",
        "mode_damping_loss_aJ_per_period",
        "mode_energy_change_aJ",
    )
    transfer, drive, damping, change = (np.array(s[k]) for k in keys)
    assert np.all(np.abs(drive - damping - transfer - change / 100) < 1e-5)
    assert np.sum(drive) == pytest.approx(s["drive_work_aJ_per_period"], rel=1e-9)
    assert np.sum(damping) == pytest.approx(s["damping_loss_aJ_per_period"], rel=1e-9)
    # a conservative force does no net work (up to its potential's change between the window's
    # ends, and the scheme's error), yet moves energy between the modes (Santos' inter-modal
    # transfer): mode 1 gives what mode 2 takes. Measured: E_T = -4.13e-3 / +4.13e-3 aJ/period,
    # sum 2.9e-6 (7e-4 of either; 2e-4 at 2 ns)
    assert abs(transfer[0]) > 1e-3
    assert abs(np.sum(transfer)) < 1e-2 * abs(transfer[0])
