# %% [markdown]
# # Nonlinear dynamics of the tapping cantilever
#
# Steady states at a fixed base height over a flat sample (height 0), from `afmjax.dynamics`:
# approach-retract curves (the attractive / repulsive bistability of Garcia and San Paulo 1999),
# Poincare (stroboscopic) bifurcation diagrams against base height, drive frequency and a
# feedback gain, and regime maps over (base height, drive frequency) and over the gain plane.
# Each point is one settle run plus an observed window; the regime classifier reads the
# stroboscopic samples (free, period-1, period-n, chaotic / aperiodic, probe loss). Runs are
# kept short here (under two minutes in all); the tests use longer ones.

# %%
import matplotlib.pyplot as plt
import numpy as np

import afmjax as aj
from afmjax import dynamics as dyn
from afmjax.plotting import plot_approach, plot_bifurcation, plot_regime_map

aj.configure_xla()  # afmjax's XLA options, before the first JAX computation

tapping = aj.get_preset("tapping").params

# %% [markdown]
# ## Approach and retract
#
# Stiff sample (165 GPa), small free amplitude (A_f = 5 nm, R = 50 nm): two branches coexist,
# the attractive one (phase below -90 deg, no contact) and the repulsive one. The approach
# stays attractive past the point where the retract leaves the repulsive branch.

# %%
stiff = aj.apply_overrides(tapping, ["R=50e-9", "drive_amplitude=5e-9"])
curves = dyn.approach_retract(stiff, from_nm=5.6, to_nm=4.4, step_nm=0.2, dt=4e-9, periods=200, window=30)


def jump(rows):
    """Base height midway across the largest phase jump between neighbouring points [nm]."""
    ph = np.array([r["phase_deg"] for r in rows])
    i = int(np.argmax(np.abs(np.diff(ph))))
    return 0.5 * (rows[i]["base_nm"] + rows[i + 1]["base_nm"]), abs(ph[i + 1] - ph[i])


(b_in, d_in), (b_out, d_out) = jump(curves["approach"]), jump(curves["retract"])
print(
    f"approach jumps at b = {b_in:.2f} nm ({d_in:.0f} deg), retract at {b_out:.2f} nm ({d_out:.0f} deg):"
    f" hysteresis {b_out - b_in:.2f} nm"
)
plot_approach(curves, title="stiff sample, A_f = 5 nm, R = 50 nm")

# %% [markdown]
# Soft sample (1 GPa), large free amplitude (50 nm): one branch, no hysteresis.

# %%
soft = aj.apply_overrides(tapping, ["R=20e-9", "E_sample=1e9"])
curves_soft = dyn.approach_retract(soft, from_nm=51, to_nm=45, step_nm=0.5, dt=4e-9, periods=300, window=50)
gap = max(
    abs(a["phase_deg"] - r["phase_deg"])
    for a, r in zip(curves_soft["approach"], curves_soft["retract"][::-1], strict=True)
)
print(f"largest approach-retract phase difference: {gap:.3f} deg")
plot_approach(curves_soft, title="soft sample, A_f = 50 nm, R = 20 nm")

# %% [markdown]
# ## Bifurcation diagrams
#
# `thesis-single` (driven at 100 kHz, a third of the resonance) with restitution 0.5: period-1
# impacting at low base heights, period doubling near 43 nm, then irregular motion.

# %%
single = aj.replace(aj.get_preset("thesis-single").params, restitution=0.5)
bases = np.linspace(38e-9, 48e-9, 11)
diagram = dyn.bifurcation(single, "base", bases, dt=2e-9, periods=200, window=32)
for b, regime, period in zip(bases, diagram["regimes"], diagram["periods"], strict=True):
    print(f"b = {b * 1e9:5.1f} nm: {regime}" + (f" ({period})" if regime == "period-n" else ""))
plot_bifurcation(diagram, scale=1e9, unit="nm", title="thesis-single, r = 0.5: against base height")

# %%
freqs = np.linspace(90e3, 110e3, 9)
at44 = aj.replace(single, base=44e-9)
by_f = dyn.bifurcation(at44, "drive_frequency", freqs, dt=2e-9, periods=200, window=32)
print(dict(zip((freqs / 1e3).round(1).tolist(), by_f["regimes"], strict=True)))
plot_bifurcation(by_f, scale=1e-3, unit="kHz", title="thesis-single, r = 0.5, b = 44 nm: against drive frequency")

# %% [markdown]
# Against a feedback gain: `tapping` with a lock-in PI loop engaged over the flat (every value
# starts engaging from the free oscillation). The impacting tapping orbit is aperiodic at any
# gain (the exact reset at r = 0.9 below ~0.99 A_f); high integral gains make the loop swing the
# base off the sample (probe loss).

# %%
control, spec = aj.make_control("pi", kp=5.0, ki=2e4, estimator="lockin")
kis = np.geomspace(1e4, 1e6, 7)
by_ki = dyn.bifurcation(tapping, "ki", kis, dt=8e-9, periods=300, window=100, control=control, loop=spec)
print(dict(zip(kis.round(-2).tolist(), by_ki["regimes"], strict=True)))
fig = plot_bifurcation(by_ki, unit="1/s", title="tapping, lock-in PI, Kp = 5: against Ki")
fig.axes[0].set_xscale("log")

# %% [markdown]
# ## Regime maps
#
# Over (base height, drive frequency) on `thesis-single`, r = 0.5, and over the gain plane of
# the lock-in PI loop on `tapping`.

# %%
axes = ("base", np.linspace(40e-9, 48e-9, 5)), ("drive_frequency", np.linspace(90e3, 110e3, 3))
regimes = dyn.regime_map(single, *axes, dt=2e-9, periods=150, window=32)
plot_regime_map(regimes, title="thesis-single, r = 0.5")

# %%
gains = dyn.regime_map(
    tapping,
    ("kp", np.geomspace(1.0, 100.0, 4)),
    ("ki", np.geomspace(1e4, 1e6, 4)),
    dt=8e-9,
    periods=200,
    window=64,
    control=control,
    loop=spec,
)
fig = plot_regime_map(gains, title="tapping, lock-in PI over the flat")
fig.axes[0].set_xscale("log")
fig.axes[0].set_yscale("log")
plt.show()
