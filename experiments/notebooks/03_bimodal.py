# %% [markdown]
# # Bimodal AFM: why the dissertation's loop did not converge, and one that does
#
# `thesis-bimodal` is the seed's Table 4.2 cantilever driven at both of its first two
# resonances (48.9 kHz, A01 = 10 nm; 306.2 kHz, A02 = 1 nm), forces only (no impact law).
# Section 4.2 of the dissertation closes a PI loop on an "amplitude" A = b - sigma and reports
# that no gain makes it converge. Here: that loop as written, the same gains with a lock-in on
# mode 1, and a loop that tracks: mode 1's lock-in amplitude in the loop at a gain slower than
# mode 1's amplitude time constant, mode 2's phase read as the material channel.

# %%
import matplotlib.pyplot as plt
import numpy as np

import afmjax as aj
from afmjax.reproduce import experiment

aj.configure_xla()  # afmjax's XLA options, before the first JAX computation

pre = aj.get_preset("thesis-bimodal")
p = pre.params
tau1 = 2 * p.Q[0] / (2 * np.pi * p.f[0])
print(f"mode 1: f = {p.f[0] / 1e3:.1f} kHz, Q = {p.Q[0]:.0f}: amplitude time constant 2Q/w = {tau1 * 1e3:.2f} ms")

# %% [markdown]
# ## The dissertation's loop (Kp = 0.5, Ki = 8.5 /us, A = b - sigma)
#
# With the base starting at A_r above the sample, A = b - sigma equals A_r from the first step:
# the error is zero, the loop never moves, and nothing about the cantilever enters it. Mode 1
# meanwhile builds up from rest over its 1.66 ms time constant. With mode 1's lock-in in the
# loop instead, the same gains (8.5e6 /s) are four orders of magnitude faster than the
# cantilever can answer: the base runs away.

# %%
ideal = experiment("thesis-bimodal", "flat", kp=0.5, ki=8.5, estimator="ideal")
lockin = experiment("thesis-bimodal", "flat", kp=0.5, ki=8.5, estimator="lockin", start="free")
fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex="col")
for col, (name, e) in enumerate((("ideal A = b - sigma, from rest", ideal), ("mode-1 lock-in, engaged", lockin))):
    axes[0, col].plot(e["t_us"], e["base_nm"], label="base b")
    axes[0, col].plot(e["t_us"], e["tip_nm"], lw=0.4, label="tip b + z")
    axes[0, col].set_title(name)
    axes[0, col].set_ylabel("height [nm]")
    axes[0, col].legend(fontsize=8)
    axes[1, col].plot(e["t_us"], e["error_nm"], color="tab:purple")
    axes[1, col].set_ylabel("A_r - A [nm]")
    axes[1, col].set_xlabel("t [us]")
for name, e in (("ideal", ideal), ("lock-in", lockin)):
    err = e["error_nm"]
    print(
        f"{name:8}: max |error| {np.max(np.abs(err)):8.3g} nm, base moved {np.ptp(e['base_nm']):8.3g} nm, "
        f"final mode-1 amplitude {e['tone_amplitude_nm'][-1, 0]:.2f} nm"
    )

# %% [markdown]
# ## A bimodal loop that tracks
#
# Mode 1's lock-in amplitude held at 0.9 A01 = 9 nm by a PI loop whose integral gain is slower
# than mode 1's time constant (Ki = 400 /s), over a flat whose modulus falls from 165 GPa to
# 3 GPa halfway. Mode 2's phase (the material channel) moves with the modulus while A1 stays
# put. For contrast, Ki = 4000 /s: ten times faster than mode 1 can follow, the loop falls into
# a limit cycle of slamming the tip down and losing the sample (A1 = A01 = 10 nm) for
# milliseconds at a time.

# %%
base = aj.replace(p, base=12e-9)
kw = dict(dt=1e-8, window=20, impact="none", chunk=8000)  # one trace record = 4 drive periods
periods = 1600
v = 1e-6 / (periods / p.drive_frequency[0])
x = np.array([0.0, 0.5e-6, 0.5e-6 + 1e-9, 1e-6])
surface = aj.with_material(aj.flat(0.0, scan_speed=v), x, np.array([p.E_sample, p.E_sample, 3e9, 3e9]))
runs = {}
for ki in (400.0, 4000.0):
    control, spec = aj.make_control("pi", ki=ki, setpoint=0.9, estimator="lockin", lockin_bandwidth=5e3)
    warm = aj.simulate(
        base, aj.flat(0.0), aj.make_run(base, periods=1500, start="free", records=1, loop=spec, **kw), control=control
    )
    run = aj.make_run(base, periods=periods, records=periods // 4, loop=spec, **kw)
    result = aj.simulate(base, surface, run, control=control, initial=warm.state)
    amp, phase = (np.asarray(a, dtype=float) for a in aj.record_tones(result, base))
    runs[ki] = (amp, np.degrees(phase))
    n = len(amp)
    stiff, soft = slice(n // 2 - 75, n // 2), slice(n - 75, n)  # the last 300 periods on each material
    print(
        f"Ki = {ki:6.0f} /s: A1 {amp[stiff, 0].mean():.2f} nm (165 GPa), {amp[soft, 0].mean():.2f} nm (3 GPa); "
        f"mode-2 phase {phase[stiff, 1].mean() * 180 / np.pi:.1f} -> {phase[soft, 1].mean() * 180 / np.pi:.1f} deg;"
        f" probe lost (A1 > 9.5 nm) {np.mean(amp[:, 0] > 9.5):.2f} of the run"
    )

# %%
t_ms = np.arange(1, n + 1) * 4 / p.drive_frequency[0] * 1e3
fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
for ki, (amp, phase_deg) in runs.items():
    a1.plot(t_ms, amp[:, 0], lw=0.8, label=f"Ki = {ki:.0f} /s")
    a2.plot(t_ms, phase_deg[:, 1], lw=0.6, label=f"Ki = {ki:.0f} /s")
a1.axhline(9.0, color="0.5", lw=0.6)
a1.set_ylabel("A1 (in the loop) [nm]")
a2.set_ylabel("mode-2 phase [deg]")
a2.set_xlabel("t [ms] (modulus 165 -> 3 GPa at the middle)")
for ax in (a1, a2):
    ax.axvline(t_ms[n // 2], color="k", lw=0.6, ls=":")
    ax.legend(fontsize=8)
plt.show()
