# %% [markdown]
# # Tuning the Z loop: Ziegler-Nichols, the dissertation's variant, SIMC, a grid and the gradient tuners
#
# The default problem of `afmjax tune` (preset `tapping`, lock-in PI, set-point 0.9 A_f, 8 ns
# steps, 600-period runs over the flat, the 10 nm ramp and the 5 nm square wave, each from the
# engaged steady state), with fewer judging replicas (6, where `afmjax tune` uses 32), fewer
# selecting ones (2), a coarser grid (4 x 4) and fewer gradient iterations (6 where the default
# is 24; two chains race the first 2, as by default) so that the notebook runs in a few
# minutes. Every method is judged on the same exact-mode runs, and its ratio to ZN-PI on
# those runs carries a paired bootstrap 95 % interval. `grad` tunes Kp, Ki and the lock-in
# bandwidth; `grad-q` also Q-control's effective Q_1 (the drive raised so that A_f and A_r
# stay). Both follow the Gaussian-smoothed gradient of the exact objective. `afmjax tune --out
# DIR` runs the full comparison.

# %%
import matplotlib.pyplot as plt
import numpy as np

import afmjax as aj
import tuning
from tuning.plots import plot_history, plot_responses, plot_sweep

aj.configure_xla()  # afmjax's XLA options, before the first JAX computation

problem = tuning.make_problem(periods=600.0)
comparison = tuning.compare(problem, replicas=6, select_replicas=2, grid=4, steps=6, traces=True, progress=False)
results = {r["method"]: r for r in comparison.results}

# %% [markdown]
# Per surface: the ISE of the amplitude error [nm^2 s], which the methods minimise, and the
# topography RMSE [nm] (b - A_r against the true height), which is what an image shows. A stiff
# proportional gain copies every fluctuation of the impacting orbit's amplitude into the base.

# %%
columns = " ".join(f"{s + ' x ZN':>12}" for s in problem.surfaces)
print(
    f"{'method':10} {'Kp':>6} {'Ki [1/s]':>9} {'f_c kHz':>7} {'Q_eff':>5} {'robust ISE':>10} {'x ZN [95 % CI]':>18} "
    f"{columns} {'wall [s]':>8}"
)
for name, r in results.items():
    g = r["gains"]
    ci = r.get("ratio_to_zn_ci95", (np.nan, np.nan))
    per = " ".join(f"{r['surfaces'][s].get('ratio_to_zn', np.nan):12.2f}" for s in problem.surfaces)
    print(
        f"{name:10} {g['kp']:6.3g} {g['ki']:9.3g} {g.get('lockin_bandwidth', 2e4) / 1e3:7.3g} "
        f"{g.get('q_effective', np.nan):5.3g} {r['objective']:10.3e} {r.get('ratio_to_zn', np.nan):5.2f} "
        f"[{ci[0]:4.2f}, {ci[1]:4.2f}] {per} {r['wall_s']:8.1f}"
    )

# %% [markdown]
# The same comparison as a picture: each method's robust ratio to ZN-PI with its paired interval
# (log scale; left of 1 is better than ZN).

# %%
fig, ax = plt.subplots(figsize=(6, 3))
names = [n for n in results if "ratio_to_zn" in results[n]]
for k, n in enumerate(names):
    lo, hi = results[n]["ratio_to_zn_ci95"]
    ax.errorbar(
        results[n]["ratio_to_zn"],
        k,
        xerr=[[results[n]["ratio_to_zn"] - lo], [hi - results[n]["ratio_to_zn"]]],
        fmt="o",
        capsize=3,
    )
ax.axvline(1.0, color="0.5", lw=0.8)
ax.set_xscale("log")
ax.set_yticks(range(len(names)), names)
ax.set_xlabel("robust ISE / ZN-PI's on the same runs")
fig.tight_layout()

# %% [markdown]
# ## Error responses
#
# A_r - A of the loop's lock-in estimate on each surface (first replica), every method.

# %%
judge = comparison.judge
fig = plot_responses(comparison.extra["traces"], problem.surfaces, judge)
for ax in fig.axes:
    ax.set_ylim(-6, 6)

# %% [markdown]
# ## The gain plane
#
# The grid's robust objective and regimes, with every method's gains.

# %%
grid = comparison.extra["grid"]
setpoint = float(aj.setpoint_nm(judge.params, problem.setpoint))  # A_r [nm]
labels = tuning.regimes(grid["metrics"], setpoint)
fig, (a, b) = plot_sweep(grid["values"], grid["objective"], labels, 4)
for k, (name, r) in enumerate(results.items()):
    for ax in (a, b):  # hollow markers of shrinking size: methods that pick the same gains stay visible
        ax.plot(r["gains"]["ki"], r["gains"]["kp"], "osD^v"[k % 5], mfc="none", ms=12 - 1.5 * k, mew=1.5, label=name)
a.legend(fontsize=7, loc="lower left")

# %% [markdown]
# ## The gradient tuners' paths
#
# With the smoothing gradient every iteration's value is the exact objective on the selecting
# runs; the tuner keeps the best one.

# %%
for key, label in (("history", "grad"), ("history_q", "grad-q")):
    history = comparison.extra[key]
    plot_history(history)
    plt.title(label)
    best = min(h["exact_objective"] for h in history if h["exact_objective"] is not None)
    print(f"{label}: first {history[0]['exact_objective']:.3e}, best {best:.3e} in {len(history)} iterations")
plt.show()
