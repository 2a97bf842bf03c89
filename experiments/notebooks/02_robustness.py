# %% [markdown]
# # Robustness: gains tuned on one surface, run on the others
#
# The dissertation tunes its PID on each test surface by hand and finds that no single gain set
# serves the flat, the ramp and the square wave. Here one exact-mode sweep over a Kp x Ki grid
# gives every surface's own best gains and the multi-surface (robust) best by the mean and by the
# worst case; each is then judged on every surface with replicated runs (the impacting loop
# scatters a single run's ISE by 20-50 %, so each judged value is a mean of 4 runs started
# 1e-3 nm apart, with its standard error).
# Problem: `tapping`, lock-in PI, set-point 0.9 A_f, 300-period runs from the engaged state.

# %%
import matplotlib.pyplot as plt
import numpy as np

import afmjax as aj
import tuning
from tuning.plots import plot_sweep

aj.configure_xla()  # afmjax's XLA options, before the first JAX computation

problem = tuning.make_problem(periods=300)
prep = tuning.prepare(problem)
names, values = tuning.log_grid(kp=(0.3, 30.0, 10), ki=(3e3, 1e6, 10))
# two replicas per point in the sweep: picking the minimum of single noisy runs favours lucky
# ones (the winner's curse), which the judging runs below then expose
metrics, stats = tuning.sweep(tuning.replicate(prep, 2), names, values, chunk=100, progress=False)
ise = metrics[:, :, 0]  # (points, surfaces) ISE [nm^2 s]
print(f"{values.shape[0]} gain points, {stats['computed']} chunk(s) computed")

# %%
finite = np.all(np.isfinite(ise), axis=1)
choices = {}
for i, surface in enumerate(problem.surfaces):
    choices[f"tuned on {surface}"] = int(np.nanargmin(np.where(finite, ise[:, i], np.nan)))
choices["robust (mean)"] = int(np.nanargmin(np.where(finite, ise.mean(axis=1), np.nan)))
choices["robust (worst)"] = int(np.nanargmin(np.where(finite, ise.max(axis=1), np.nan)))
judge = tuning.replicate(prep, 4)
table = {}
for label, k in choices.items():
    gains = dict(zip(names, values[k].tolist(), strict=True))
    m, se = tuning.evaluate(judge, gains)[:2]
    table[label] = (gains, m[:, 0], se[:, 0])
header = " ".join(f"{s + ' ISE':>18}" for s in problem.surfaces)
print(f"{'gains':16} {'Kp':>7} {'Ki [1/s]':>9} {header} {'mean':>9} {'worst':>9}")
for label, (g, m, se) in table.items():
    cells = " ".join(f"{a:9.3g} +- {b:<5.1g}" for a, b in zip(m, se, strict=True))
    print(f"{label:16} {g['kp']:7.3g} {g['ki']:9.3g} {cells} {m.mean():9.3g} {m.max():9.3g}")

# %% [markdown]
# Each row's gains on each surface, relative to the best of that column: a set tuned on the flat
# is too gentle for the square wave's edges, a set tuned on the square wave buys its edges with
# noise on the flat.

# %%
labels = list(table)
rel = np.array([table[k][1] for k in labels])
rel = rel / rel.min(axis=0, keepdims=True)
fig, ax = plt.subplots(figsize=(7.5, 3.8))
im = ax.imshow(np.log10(rel), cmap="magma_r", vmin=0, aspect="auto")
for (i, j), r in np.ndenumerate(rel):
    ax.text(j, i, f"{r:.1f}x", ha="center", va="center", color="w" if np.log10(r) > 0.6 else "k", fontsize=9)
ax.set_xticks(range(len(problem.surfaces)), [f"run on\n{s}" for s in problem.surfaces])
ax.set_yticks(range(len(labels)), labels)
fig.colorbar(im, ax=ax, label="log10 ISE / best on that surface")
fig.tight_layout()

# %% [markdown]
# The sweep's robust objective (mean over the three surfaces) and its regimes, with each
# choice's gains.

# %%
objective = ise.mean(axis=1)
regimes = tuning.regimes(metrics, float(aj.setpoint_nm(prep.params, problem.setpoint)))  # A_r [nm]
fig, (a, b) = plot_sweep(values, objective, regimes, 10)
for k, (label, (g, _, _)) in enumerate(table.items()):
    for ax in (a, b):  # hollow markers of shrinking size: choices that coincide stay visible
        ax.plot(g["ki"], g["kp"], "osD^v"[k % 5], mfc="none", ms=12 - 1.5 * k, mew=1.5, label=label)
a.legend(fontsize=7, loc="lower left")
plt.show()
