"""An event-driven reference for the single-mode impact oscillator, written independently of
afmjax (SciPy DOP853 between events; the DMT force and reset law coded here from eq. 3.1-3.4).

Units: nm, us, nN, 1e-12 kg (the same scaling as afmjax's internals, chosen independently here
only so that tolerances are O(1)).
"""

import math

import numpy as np
from scipy.integrate import solve_ivp


def single_mode_constants(k, f, Q, drive_hz, A_free, phase, H, R, a0, E_t, nu_t, E_s, nu_s, r, base):
    """SI in, internal units out."""
    w = 2 * math.pi * f * 1e-6
    m = k / (2 * math.pi * f) ** 2 / 1e-12
    wd = 2 * math.pi * drive_hz * 1e-6
    F_d = m * (A_free * 1e9) * math.hypot(w**2 - wd**2, w * wd / Q)
    E_star = 1.0 / ((1 - nu_t**2) / E_t + (1 - nu_s**2) / E_s) / 1e9
    return dict(
        w=w,
        g=w / Q,
        m=m,
        wd=wd,
        F_d=F_d,
        psi=phase,
        hr6=H / 1e-18 * (R * 1e9) / 6,
        a0=a0 * 1e9,
        c_rep=4.0 / 3.0 * E_star * math.sqrt(R * 1e9),
        r=r,
        base=base * 1e9,
    )


def constants_from(p, sigma):
    """`single_mode_constants` read off a one-mode parameter set with fields named as afmjax's
    `Params` (only its numbers are used), for a flat sample at height ``sigma`` [m]."""
    one = lambda x: float(np.asarray(x).ravel()[0])  # noqa: E731
    c = single_mode_constants(
        one(p.k),
        one(p.f),
        one(p.Q),
        one(p.drive_frequency),
        one(p.drive_amplitude),
        one(p.drive_phase),
        p.H,
        p.R,
        p.a0,
        p.E_tip,
        p.nu_tip,
        p.E_sample,
        p.nu_sample,
        p.restitution,
        p.base,
    )
    c["base"] -= sigma * 1e9
    return c


def dmt(l, c):
    if l > c["a0"]:
        return -c["hr6"] / l**2
    return -c["hr6"] / c["a0"] ** 2 + c["c_rep"] * (c["a0"] - l) ** 1.5


def solve(c, t_end, z0=0.0, v0=0.0, sigma=0.0, rtol=1e-11, atol=1e-11, max_impacts=10**6):
    """Integrate to ``t_end`` [us]; returns impact times/speeds and a dense sampler of z(t)."""

    def rhs(t, y):
        z, v = y
        l = c["base"] + z - sigma
        a = -(c["w"] ** 2) * z - c["g"] * v + (c["F_d"] * math.sin(c["wd"] * t + c["psi"]) + dmt(l, c)) / c["m"]
        return [v, a]

    def hit(t, y):
        return c["base"] + y[0] - sigma

    hit.terminal, hit.direction = True, -1

    def kink(t, y):  # the DMT force's derivative jumps at l = a0: restart there for full accuracy
        return c["base"] + y[0] - sigma - c["a0"]

    kink.terminal, kink.direction = True, 0
    t, y = 0.0, np.array([z0, v0], float)
    times, speeds, pieces = [], [], []
    while t < t_end and len(times) < max_impacts:
        sol = solve_ivp(
            rhs, (t, t_end), y, method="DOP853", rtol=rtol, atol=atol, events=(hit, kink), dense_output=True
        )
        pieces.append((sol.t[0], sol.t[-1], sol.sol))
        t, y = sol.t[-1], sol.y[:, -1].copy()
        if sol.status == 1:
            if sol.t_events[0].size:  # impact: reverse with restitution
                times.append(t)
                speeds.append(-y[1])
                y[1] = -c["r"] * y[1]
            # nudge past the event so it is not found again at the start of the next piece
            t_next = t + 1e-9
            y = y + np.array(rhs(t, y)) * 1e-9
            t = t_next
    return np.array(times), np.array(speeds), pieces


def sample(pieces, t):
    out = np.empty_like(t)
    for i, ti in enumerate(t):
        for a, b, s in pieces:
            if a <= ti <= b:
                out[i] = s(ti)[0]
                break
    return out
