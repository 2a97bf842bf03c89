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

import afmjax as aj
import tuning
from tuning.plots import plot_history, plot_responses, plot_sweep

problem = tuning.make_problem(periods=600.0)
comparison = tuning.compare(problem, replicas=2, grid=4, steps=6, learning_rate=0.5, traces=True, progress=False)
results = {r["method"]: r for r in comparison.results}

# %% [markdown]
# Per surface: the ISE of the amplitude error [nm^2 s], which the methods minimise, and the
# topography RMSE [nm] (b - A_r against the true height), which is what an image shows. A stiff
# proportional gain copies every fluctuation of the impacting orbit's amplitude into the base.

# %%
columns = " ".join(f"{s + ' ISE':>11} {'RMSE':>6}" for s in problem.surfaces)
print(f"{'method':10} {'Kp':>7} {'Ki [1/s]':>9} {'robust ISE [nm^2 s]':>22} {columns} {'evals':>6} {'wall [s]':>8}")
for name, r in results.items():
    g = r["gains"]
    per = " ".join(f"{r['surfaces'][s]['ise_nm2_s']:11.2e} {r['surfaces'][s]['topography_rmse_nm']:6.2f}"
                   for s in problem.surfaces)  # fmt: skip
    print(f"{name:10} {g['kp']:7.3g} {g['ki']:9.3g} {r['objective']:12.3e} +- {r['objective_se']:.1e} {per} "
          f"{r['evaluations']:6d} {r['wall_s']:8.1f}")  # fmt: skip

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
# ## The gradient tuner's path
#
# The smooth-mode objective it follows (penalty contact of 200 ns, r = 0.3) and the exact-mode
# objective it is judged by, every third iteration.

# %%
history = comparison.extra["history"]
plot_history(history)
ex = [(h["iteration"], h["exact_objective"]) for h in history if h["exact_objective"] is not None]
ratio = [e / history[i]["smooth_objective"] for i, e in ex]
print("exact / smooth objective at the exact evaluations:", np.round(ratio, 1).tolist())
plt.show()
