"""Ziegler-Nichols ultimate-gain tuning, automated: an oscillation detector, bisection on Kp, the
classic rules.

`decay_ratio` reads an error trace: the ratio of the late peaks' size to the early peaks' size
(peaks measured about the trace's late mean), so < 1 is a decaying oscillation and >= 1 one that
is sustained or growing. `ultimate_gain` bisects Kp (Ki = Kd = 0) between a stable and an
unstable gain on that detector and reads the period Tu from the peak spacing at Ku. `zn_rules`
applies Ziegler and Nichols' PI and PID rules (Kp = 0.45 Ku, Ti = Tu / 1.2; Kp = 0.6 Ku, Ti = Tu / 2,
Td = Tu / 8), returned in afmjax's gains (Ki = Kp / Ti [1/s], Kd = Kp Td [s]).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

__all__ = ["half_cycles", "decay_ratio", "oscillation_period", "ultimate_gain", "zn_rules", "Ultimate"]


def _peaks(e):
    """Indices of the strict local maxima of |e - mean|, one per half cycle."""
    d = np.abs(e)
    inner = (d[1:-1] > d[:-2]) & (d[1:-1] >= d[2:])
    sign_change = np.nonzero(np.diff(np.signbit(e)))[0]
    idx = np.nonzero(inner)[0] + 1
    # keep the largest |e| between consecutive zero crossings: one peak per half cycle
    out = []
    for a, b in zip(sign_change[:-1], sign_change[1:], strict=True):
        inside = idx[(idx > a) & (idx <= b)]
        if inside.size:
            out.append(inside[np.argmax(d[inside])])
    return np.asarray(out, dtype=int)


def half_cycles(e) -> int:
    """Number of half cycles of ``e``'s oscillation about its late mean (one peak each)."""
    e = np.asarray(e, dtype=float)
    return int(_peaks(e - np.mean(e[len(e) // 2 :])).size)


def decay_ratio(e, *, min_peaks: int = 6, min_amplitude: float = 0.0) -> float:
    """Late-to-early peak size of the oscillation in ``e`` (first and last third of its peaks,
    about the mean of the trace's last half); 0 if it has fewer than ``min_peaks`` half cycles
    (no oscillation) or its late peaks are below ``min_amplitude`` (noise, not a loop
    oscillation), inf if it blew up. Sustained: ~1; growing: > 1; decaying: < 1."""
    e = np.asarray(e, dtype=float)
    if not np.all(np.isfinite(e)) or np.max(np.abs(e)) > 1e150:
        return float("inf")  # blew up: growing
    e = e - np.mean(e[len(e) // 2 :])
    pk = _peaks(e)
    if pk.size < min_peaks:
        return 0.0
    third = max(1, pk.size // 3)
    early, late = np.abs(e[pk[:third]]).mean(), np.abs(e[pk[-third:]]).mean()
    if late < min_amplitude:
        return 0.0
    return float(late / early) if early > 0 else 0.0


def oscillation_period(t, e) -> float:
    """Mean period of the oscillation in ``e`` from its zero crossings about the late mean [t's unit]."""
    e = np.asarray(e, dtype=float)
    e = e - np.mean(e[len(e) // 2 :])
    cross = np.nonzero(np.diff(np.signbit(e)))[0]
    if cross.size < 3:
        return float("nan")
    return float(2.0 * (t[cross[-1]] - t[cross[0]]) / (cross.size - 1))


class Ultimate(NamedTuple):
    ku: float
    tu: float
    evaluations: int


def ultimate_gain(
    error_trace: Callable,
    kp_low: float,
    kp_high: float,
    *,
    rel_tol: float = 0.01,
    max_evaluations: int = 40,
    min_amplitude: float = 0.0,
) -> Ultimate:
    """Bisect Kp in [``kp_low``, ``kp_high``] (geometric midpoints) for the gain at which the error
    oscillation stops decaying. ``error_trace(kp)`` -> (t [s], e): the P-only loop's error after a
    disturbance. ``kp_low`` must decay and ``kp_high`` must not; raises ValueError otherwise."""
    lo, hi = float(kp_low), float(kp_high)
    if not 0 < lo < hi:
        raise ValueError(f"kp bracket must satisfy 0 < kp_low < kp_high, got {lo}, {hi}")
    n = 0
    for kp, want in ((lo, False), (hi, True)):
        _, e = error_trace(kp)
        n += 1
        if (decay_ratio(e, min_amplitude=min_amplitude) >= 1.0) != want:
            raise ValueError(f"kp = {kp:g} {'does not' if want else 'already'} sustain an oscillation")
    while hi / lo > 1.0 + rel_tol and n < max_evaluations:
        mid = np.sqrt(lo * hi)
        _, e = error_trace(mid)
        n += 1
        if decay_ratio(e, min_amplitude=min_amplitude) >= 1.0:
            hi = mid
        else:
            lo = mid
    ku = np.sqrt(lo * hi)
    t, e = error_trace(ku)
    return Ultimate(float(ku), oscillation_period(np.asarray(t), e), n + 1)


def zn_rules(ku: float, tu: float) -> dict:
    """Ziegler-Nichols closed-loop rules in afmjax's gains: {'pi': {...}, 'pid': {...}}."""
    kp_pi, ti_pi = 0.45 * ku, tu / 1.2
    kp_pid, ti_pid, td_pid = 0.6 * ku, tu / 2.0, tu / 8.0
    return {
        "pi": {"kp": kp_pi, "ki": kp_pi / ti_pi},
        "pid": {"kp": kp_pid, "ki": kp_pid / ti_pid, "kd": kp_pid * td_pid},
    }
