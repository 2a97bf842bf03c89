# %% [markdown]
# # Tuning the Z loop: Ziegler-Nichols, the dissertation's variant, SIMC, a grid and the gradient
#
# The default problem of `afmjax tune` (preset `tapping`, lock-in PI, set-point 0.9 A_f, 8 ns
# steps, 600-period runs over the flat, the 10 nm ramp and the 5 nm square wave, each from the
# engaged steady state), with fewer judging replicas (2), a coarser grid (4 x 4) and fewer
# gradient iterations (6, at a larger step of 0.5 in log gain) so that the notebook runs in
# under two minutes. Every method is judged
# on the same exact-mode runs. `afmjax tune --out DIR` runs the full comparison.

# %%
import matplotlib.pyplot as plt
import numpy as np

import tuning
from tuning.plots import plot_sweep

problem = tuning.make_problem(periods=600.0)
comparison = tuning.compare(problem, replicas=2, grid=4, steps=6, learning_rate=0.5, traces=True, progress=False)
results = {r["method"]: r for r in comparison.results}

# %%
print(f"{'method':10} {'Kp':>7} {'Ki [1/s]':>9} {'robust ISE [nm^2 s]':>22} "
      + " ".join(f"{s:>9}" for s in problem.surfaces) + f" {'evals':>6} {'wall [s]':>8}")  # fmt: skip
for name, r in results.items():
    g = r["gains"]
    per = " ".join(f"{r['surfaces'][s]['ise_nm2_s']:9.2e}" for s in problem.surfaces)
    print(f"{name:10} {g['kp']:7.3g} {g['ki']:9.3g} {r['objective']:12.3e} +- {r['objective_se']:.1e} {per} "
          f"{r['evaluations']:6d} {r['wall_s']:8.1f}")  # fmt: skip

# %% [markdown]
# ## Error responses
#
# A_r - A of the loop's lock-in estimate on each surface (first replica), every method.

# %%
traces = comparison.extra["traces"]
judge = comparison.judge
t_ms = np.arange(1, next(iter(traces.values())).shape[1] + 1) * judge.run.record_every * judge.run.dt * 1e3
setpoint = problem.setpoint * float(judge.params.drive_amplitude[0]) * 1e9
fig, axes = plt.subplots(len(problem.surfaces), 1, figsize=(8, 7), sharex=True)
for method, est in traces.items():
    for ax, row in zip(axes, est, strict=True):
        ax.plot(t_ms, setpoint - row, lw=0.7, label=method)
for ax, s in zip(axes, problem.surfaces, strict=True):
    ax.set_ylabel(f"{s}: A_r - A [nm]")
    ax.set_ylim(-6, 6)
axes[0].legend(ncol=5, fontsize=8)
axes[-1].set_xlabel("t [ms]")

# %% [markdown]
# ## The gain plane
#
# The grid's robust objective and regimes, with every method's gains.

# %%
grid = comparison.extra["grid"]
from tuning.sweep import regimes as regime_labels  # noqa: E402

labels = regime_labels(grid["metrics"], setpoint)
fig, (a, b) = plot_sweep(grid["values"], grid["objective"], labels, 4)
for name, r in results.items():
    for ax in (a, b):
        ax.plot(r["gains"]["ki"], r["gains"]["kp"], "o", mfc="none", ms=9, mew=1.5, label=name)
a.legend(fontsize=7, loc="lower left")

# %% [markdown]
# ## The gradient tuner's path
#
# The smooth-mode objective it follows (penalty contact of 200 ns, r = 0.3) and the exact-mode
# objective it is judged by, every third iteration.

# %%
history = comparison.extra["history"]
fig, ax = plt.subplots(figsize=(6, 3.8))
ax.semilogy([h["iteration"] for h in history], [h["smooth_objective"] for h in history], "o-", label="smooth")
ex = [(h["iteration"], h["exact_objective"]) for h in history if h["exact_objective"] is not None]
ax.semilogy(*zip(*ex, strict=True), "s-", label="exact")
ax.set_xlabel("iteration")
ax.set_ylabel("robust objective [nm^2 s]")
ax.legend()
ratio = [e / history[i]["smooth_objective"] for i, e in ex]
print("exact / smooth objective at the exact evaluations:", np.round(ratio, 1).tolist())
plt.show()
